"""The live critic's wire protocol: msgpack-numpy messages (docs/serving.md).

The format policy servers such as openpi's use: every message is a msgpack map; numpy arrays
travel as `{"__ndarray__": True, "data": <bytes>, "dtype": <dtype.str>, "shape": [...]}`, numpy
scalars as `{"__npgeneric__": True, "data": <value>, "dtype": <dtype.str>}`. The server
(`features.serve`) and the client (`vfjax.client`) both pack and unpack through here, and
check tick requests with `check_tick` (the server before it touches a session, a client
before it sends).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from vfjax.formats.errors import VfError

# Array dtypes allowed on the wire: booleans, integers, floats. Object, void and complex arrays
# are refused on unpacking (an object array built from raw bytes would hold wild pointers).
WIRE_KINDS = "biuf"


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in WIRE_KINDS:
            raise TypeError(f"cannot send an array of dtype {obj.dtype}")
        return {
            "__ndarray__": True,
            "data": np.ascontiguousarray(obj).tobytes(),
            "dtype": obj.dtype.str,
            "shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in WIRE_KINDS:
            raise TypeError(f"cannot send a scalar of dtype {obj.dtype}")
        return {"__npgeneric__": True, "data": obj.item(), "dtype": obj.dtype.str}
    raise TypeError(f"cannot send an object of type {type(obj).__name__}")


def _unpack_hook(obj: dict) -> Any:
    if obj.get("__ndarray__") is True:
        dtype = np.dtype(obj["dtype"])
        if dtype.kind not in WIRE_KINDS:
            raise ValueError(f"array dtype {dtype} is not allowed on the wire")
        shape = tuple(int(n) for n in obj["shape"])
        data = obj["data"]
        if not isinstance(data, bytes):
            raise ValueError("array data must be bytes")
        need = math.prod(shape) * dtype.itemsize
        if any(n < 0 for n in shape) or need != len(data):
            raise ValueError(
                f"array of shape {list(shape)} and dtype {dtype} needs {need} bytes, "
                f"the message has {len(data)}"
            )
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if obj.get("__npgeneric__") is True:
        dtype = np.dtype(obj["dtype"])
        if dtype.kind not in WIRE_KINDS:
            raise ValueError(f"scalar dtype {dtype} is not allowed on the wire")
        return dtype.type(obj["data"])
    return obj


def pack(obj: Any) -> bytes:
    """A message (dicts, lists, numbers, strings, numpy arrays) as msgpack-numpy bytes."""
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """The inverse of `pack`; arrays come back read-only, viewing the message's bytes."""
    return msgpack.unpackb(data, object_hook=_unpack_hook, raw=False, strict_map_key=False)


# ------------------------------------------------------------------------------ requests
# What a tick request must hold, checked by the server before it touches a session (a bad
# tick leaves the session as it was) and available to a client that wants to check a request
# before sending it (`vfjax.client.CriticClient(check=True)`).

PROTOCOL = "vfjax-critic"
PROTOCOL_VERSION = 1
MIN_SIDE, MAX_SIDE = 16, 4096  # image sides the server accepts, in px


class BadRequest(VfError):
    """A request the server answers with an error; the message names the problem."""


@dataclass(frozen=True)
class TickSpec:
    """What the critic expects of a tick (the server's metadata message carries each field)."""

    cameras: tuple[str, ...]
    state_dim: int
    state_key: str
    stride_s: float
    time_features: str  # "paper" needs the episode's length: episode_duration_s or a default
    default_duration_s: float | None = None

    @classmethod
    def from_metadata(cls, meta: dict[str, Any]) -> TickSpec:
        return cls(
            cameras=tuple(meta["cameras"]),
            state_dim=int(meta["state_dim"]),
            state_key=str(meta["state_key"]),
            stride_s=float(meta["stride_s"]),
            time_features=str(meta["time_features"]),
            default_duration_s=meta.get("default_duration_s"),
        )


@dataclass
class EpisodeState:
    """What checking a tick needs of its session's episode so far."""

    tick: int = 0  # ticks answered in this episode
    last_t: float | None = None
    duration_s: float | None = None
    shapes: dict[str, tuple[int, ...]] = field(default_factory=dict)


@dataclass(frozen=True)
class Tick:
    """A checked tick: the images as sent, the state as float32, the time and the episode's
    length for the time features, whether it starts an episode, the image shapes."""

    images: dict[str, np.ndarray]
    state: np.ndarray
    t: float
    duration: float | None
    fresh: bool
    shapes: dict[str, tuple[int, ...]]


def request_kind(message: Any) -> tuple[str, bool]:
    """("reset", True) for a reset alone, ("tick", reset) for a tick; BadRequest otherwise."""
    if not isinstance(message, dict):
        raise BadRequest(f"a request must be a map, got {type(message).__name__}")
    reset = message.get("reset", False)
    if not isinstance(reset, bool):
        raise BadRequest("reset must be true or false")
    if "images" not in message and "state" not in message:
        if reset:
            return "reset", True
        raise BadRequest("a tick needs images and state (or send {reset: true})")
    return "tick", reset


def _finite_number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise BadRequest(f"{name} must be a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise BadRequest(f"{name} must be finite, got {value}")
    return value


def check_tick(m: dict[str, Any], spec: TickSpec, episode: EpisodeState, reset: bool) -> Tick:
    """Everything about a tick request checked against the spec and the episode so far."""
    images = m.get("images")
    if not isinstance(images, dict):
        raise BadRequest("images must be a map of camera name to uint8 [H, W, 3] array")
    missing = [c for c in spec.cameras if c not in images]
    if missing:
        raise BadRequest(
            f"missing camera(s) {', '.join(missing)} (the critic needs {', '.join(spec.cameras)})"
        )
    fresh = reset or episode.tick == 0
    shapes = {}
    for camera in spec.cameras:
        img = images[camera]
        if not isinstance(img, np.ndarray):
            raise BadRequest(f"camera {camera}: image must be an array, got {type(img).__name__}")
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise BadRequest(
                f"camera {camera}: image is {img.dtype} {list(img.shape)}, expected uint8 "
                "[H, W, 3] (RGB, channels last)"
            )
        h, w = img.shape[:2]
        if not (MIN_SIDE <= h <= MAX_SIDE and MIN_SIDE <= w <= MAX_SIDE):
            raise BadRequest(
                f"camera {camera}: image is {h}x{w}, sides must be {MIN_SIDE} to {MAX_SIDE} px"
            )
        before = episode.shapes.get(camera)
        if not fresh and before is not None and before != img.shape:
            raise BadRequest(
                f"camera {camera}: image is {h}x{w}, this episode's earlier ticks were "
                f"{before[0]}x{before[1]} (send reset: true to start a new episode)"
            )
        shapes[camera] = img.shape
    state = m.get("state")
    if isinstance(state, list | tuple):
        try:
            state = np.asarray(state, np.float32)
        except (TypeError, ValueError):
            raise BadRequest("state must be a list of numbers") from None
    if not isinstance(state, np.ndarray) or state.dtype.kind not in "biuf":
        raise BadRequest(f"state must be a numeric array of length {spec.state_dim}")
    if state.shape != (spec.state_dim,):
        raise BadRequest(
            f"state has shape {list(state.shape)}, expected [{spec.state_dim}] ({spec.state_key})"
        )
    state = state.astype(np.float32)
    if not np.all(np.isfinite(state)):
        raise BadRequest("state has non-finite values")
    previous = None if fresh else episode.last_t
    if "timestamp" in m:
        t = _finite_number(m["timestamp"], "timestamp")
    else:  # a client that sends none is taken to tick at the stride
        t = (0 if fresh else episode.tick) * spec.stride_s
    if t < 0:
        raise BadRequest(f"timestamp {t} s is negative (seconds since the episode start)")
    if previous is not None and t <= previous:
        raise BadRequest(
            f"timestamp {t:g} s is not after the previous tick's {previous:g} s "
            "(send reset: true to start a new episode)"
        )
    duration = episode.duration_s
    if fresh:
        duration = None
        if "episode_duration_s" in m:
            duration = _finite_number(m["episode_duration_s"], "episode_duration_s")
            if duration <= 0:
                raise BadRequest("episode_duration_s must be > 0")
        elif spec.time_features == "paper":
            duration = spec.default_duration_s
    return Tick(images, state, t, duration, fresh, shapes)


def advance(episode: EpisodeState, tick: Tick) -> None:
    """The episode after `tick` was answered (what the next tick is checked against)."""
    if tick.fresh:
        episode.tick, episode.shapes = 0, {}
    episode.tick += 1
    episode.last_t = tick.t
    episode.duration_s = tick.duration
    episode.shapes = dict(tick.shapes)
