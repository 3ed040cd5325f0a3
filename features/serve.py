"""The live critic server: an exported ValueFormer and its frozen encoder behind a websocket.

In the style of the policy servers robot teams already run (openpi's `WebsocketPolicyServer`):
msgpack-numpy messages (`vfjax.formats.wire` defines the wire format and checks requests), one metadata message on
connect, an HTTP health check (`GET /healthz`) on the same port.

Each connection is a session with its own rolling window of the last `seq_len` ticks, left-padded
with the episode's first tick until it fills (what `vfjax.windows.window_rows` does to the store's
rows in training). A tick crops the views, encodes every view in one batched forward pass whose
features stay on the device, appends them to the window and runs the head; the answer carries
`v_mc`, `v_bin`, `p_fail = 1 - v_bin`, whether `p_fail` crosses the alert threshold, and the
per-stage timings. An ensemble export averages its members' probabilities.

Ticks of all sessions run one at a time on a single worker thread (the device is shared with
the policy; serialising keeps the critic's demand bounded), while the event loop keeps
receiving, answering health checks and sending. A bad request (undecodable, oversized, a
missing camera, a wrong image shape, a state of the wrong length, a timestamp that goes
backwards) gets an error reply that names the problem; the session's window is left as it
was and every session goes on. A client that disconnects frees its session.

The same port serves the operator's monitor page (`GET /monitor`, pushed snapshots on the
websocket `/monitor/ws`, one JSON snapshot at `GET /monitor/snapshot`): every session's `V_mc`
and `p_fail` over the last minute with the threshold, the server's alert, its latest camera
frames (downscaled), tick latency and lateness. What the page shows is recorded on the event
loop after each reply (a tuple appended to a bounded deque); thumbnails and JSON are made on
two threads of the monitor's own, and frames are kept only while a monitor is connected: the
critic's thread never waits on a monitor, and a monitor too slow to take its snapshots is closed.
The monitor answers only for a host name a DNS-rebinding page cannot use (localhost, an IP
address, the --host name) and refuses other sites' origins.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import html
import io
import ipaddress
import itertools
import json
import logging
import os
import signal
import socket
import threading
import time
import traceback
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from http import HTTPStatus
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import numpy as np
import torch

from features.encoders import EncoderError, ViewEncoder, family, family_of, load_encoder
from features.model_torch import load_exported
from features.views import View, ViewSet
from vfjax.formats.auth import HEADER, key_matches
from vfjax.formats.export import ExportError, load_export_config
from vfjax.formats.store import encoder_provenance
from vfjax.formats.wire import (
    PROTOCOL,
    PROTOCOL_VERSION,
    BadRequest,
    Tick,
    TickSpec,
    check_tick,
    pack,
    request_kind,
    unpack,
)

log = logging.getLogger("vfjax.serve")


@dataclass(frozen=True)
class ServeOptions:
    threshold: float | None = None  # overrides the export's alert threshold
    threshold_rule: str = "export"  # "export" (its alert.threshold), or "conformal"
    sustain: int | None = None  # ticks in a row above the threshold to alert (export's default)
    duration_s: float | None = None  # nominal episode length for time_features "paper"
    max_message_bytes: int = 32 << 20  # larger requests get an error reply
    max_sessions: int = 32
    # Requests per second one connection may send on average, with a second's worth of burst
    # (0: no limit); above it a request gets an error reply at once, without being encoded. A
    # policy queries the critic at about 2 Hz.
    max_rate_hz: float = 0.0


# --------------------------------------------------------------------------------- encoder


def export_views(config: dict[str, Any]) -> ViewSet:
    return ViewSet(
        tuple(
            View(v["name"], v["camera"], None if v["box"] is None else tuple(v["box"]))
            for v in config["views"]
        ),
        source="the export's config.json",
    )


def build_encoder(
    config: dict[str, Any],
    weights: Path | None = None,
    size: str | None = None,
    device: torch.device | str = "cpu",
    *,
    bf16: bool = False,
    tf32: bool = True,
    allow_other_encoder: bool = False,
    name: str | None = None,
) -> ViewEncoder:
    """The encoder the export's feature store was made with, at its resolution and views.

    The family is the store's (`name`, when given, must be it: another family's features are
    other numbers). Without `weights`, the export must record a random-initialised encoder,
    rebuilt from its seed (tests and demos), or a family whose weights install with the package
    (EfficientNet-Lite0). Whatever the weights, their digest must match the store's unless
    `allow_other_encoder`: features of another encoder would make the critic's answers meaningless.
    """
    enc = config["encoder"]
    try:
        fam = family_of(enc)
        if name is not None and family(name) is not fam:
            raise ExportError(
                f"--encoder {name}, but the feature store was encoded with {enc['name']} "
                f"({encoder_provenance(enc)}): serve with --encoder {fam.name}"
            )
        size = size or enc.get("size")
        if fam.sizes and size is None:
            raise ExportError(
                f"the export's encoder has no named size; pass --encoder-size {'/'.join(fam.sizes)}"
            )
        if enc.get("size") and size != enc["size"] and not allow_other_encoder:
            raise ExportError(
                f"--encoder-size {size}, but the feature store was encoded with {enc['name']} "
                f"({encoder_provenance(enc)})"
            )
        if weights is None and not enc.get("random_init") and fam.needs_weights:
            raise ExportError(
                f"the export's features come from {encoder_provenance(enc)}; pass "
                "--encoder-weights with those weights"
            )
        random_init = weights is None and bool(enc.get("random_init"))
        model, info = load_encoder(
            fam.name, None if weights is None else Path(weights), size=size,
            random_init=random_init, seed=int(enc.get("seed") or 0),
        )  # fmt: skip
    except EncoderError as e:
        raise ExportError(str(e)) from None
    want = None if enc.get("random_init") else enc.get("weights_sha256")
    if info["weights_sha256"] != want and not allow_other_encoder:
        given = f"--encoder-weights {weights}" if weights else f"the installed {fam.name} weights"
        got = (info["weights_sha256"] or "random")[:12]
        raise ExportError(
            f"{given} (sha256 {got}...) are not the weights the feature store was made with "
            f"({encoder_provenance(enc)}); pass --allow-other-encoder to serve anyway"
        )
    if info["view_dim"] != config["view_dim"]:
        raise ExportError(
            f"the encoder gives {info['view_dim']}-dim features per view, the model expects "
            f"{config['view_dim']}"
        )
    return ViewEncoder(
        model, info, export_views(config), int(enc["resolution"]), device, bf16=bf16, tf32=tf32
    )


# --------------------------------------------------------------------------------- sessions


@dataclass
class Session:
    id: int
    seq_len: int
    feats: deque = field(init=False)  # per tick: [F] on the device
    states: deque = field(init=False)  # [Q]
    times: deque = field(init=False)  # [T]
    tick: int = 0  # ticks answered in this episode
    total_ticks: int = 0
    last_t: float | None = None
    duration_s: float | None = None  # the episode's nominal length (time_features "paper")
    above_run: int = 0  # consecutive ticks at or above the threshold (the sustained-alert rule)
    shapes: dict[str, tuple[int, ...]] = field(default_factory=dict)
    # The last tick's frames of the export's cameras (references, no copy), kept for the
    # monitor only while one is connected (`Critic.keep_images`).
    images: dict[str, np.ndarray] | None = None

    def __post_init__(self):
        self.reset()

    def reset(self) -> None:
        self.feats, self.states, self.times = (deque(maxlen=self.seq_len) for _ in range(3))
        self.tick, self.last_t, self.duration_s, self.above_run = 0, None, None, 0
        self.shapes = {}

    def window(self, items, new: torch.Tensor | None = None) -> torch.Tensor:
        """[1, seq_len, ...]: the last seq_len ticks (with `new` appended, the session itself
        left as it is), left-padded with the episode's first."""
        rows = list(items) + ([] if new is None else [new])
        rows = rows[-self.seq_len :]
        rows = [rows[0]] * (self.seq_len - len(rows)) + rows
        return torch.stack(rows)[None]


@contextlib.contextmanager
def _full_float32(device: torch.device):
    """The head in full float32 even where the encoder may use TF32 (a process-wide switch;
    every tick runs on the one worker thread, so switching it around the head is safe)."""
    if device.type != "cuda":
        yield
        return
    before = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32 = before


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class Critic:
    """The model, the encoder and the tick; thread-confined to the server's worker thread."""

    def __init__(self, export_dir: str | Path, encoder: ViewEncoder, options: ServeOptions):
        self.config = load_export_config(export_dir)
        self.encoder, self.options = encoder, options
        self.device = encoder.device
        self.model, _ = load_exported(export_dir, self.device)
        c = self.config
        self.model_cfg = c["model"]
        self.seq_len = int(self.model_cfg["seq_len"])
        self.cameras = tuple(c["cameras"])
        self.state_dim = int(c["state_dim"])
        self.stride_s = float(c["stride_s"])
        self.time_rule = c["time_features"]
        if [v.to_json() for v in encoder.views.views] != c["views"]:
            raise ExportError("the encoder's views are not the export's")
        if encoder.resolution != int(c["encoder"]["resolution"]):
            raise ExportError(
                f"encoder resolution {encoder.resolution} px, the store's {c['encoder']['resolution']}"
            )
        self.threshold, self.threshold_source = self._threshold()
        self.sustain = int(c["alert"].get("sustain_samples", 1))
        if self.options.sustain is not None:
            if self.options.sustain < 1:
                raise ExportError(f"--sustain {self.options.sustain} must be >= 1")
            self.sustain = int(self.options.sustain)
        stored = c.get("features_dtype", "float32")
        self.features_dtype = None if stored == "float32" else getattr(torch, stored)
        self._ids = itertools.count(1)
        self.keep_images = False  # set by the server while a monitor is connected
        self.spec = TickSpec(
            cameras=self.cameras,
            state_dim=self.state_dim,
            state_key=c["state_key"],
            stride_s=self.stride_s,
            time_features=self.time_rule,
            default_duration_s=self.default_duration()[0] if self.time_rule == "paper" else None,
        )

    def _threshold(self) -> tuple[float, str]:
        o, alert = self.options, self.config["alert"]
        if o.threshold is not None:
            if not 0.0 <= o.threshold <= 1.0:
                raise ExportError(f"--threshold {o.threshold} is not in [0, 1]")
            return float(o.threshold), "--p-fail-threshold"
        if o.threshold_rule == "conformal":
            if alert.get("conformal_threshold") is None:
                raise ExportError("the export's evaluation recorded no conformal threshold")
            return float(alert["conformal_threshold"]), f"{alert['threshold_source']} (conformal)"
        if o.threshold_rule != "export":
            raise ExportError(f"threshold rule {o.threshold_rule!r}: export or conformal")
        source = alert["threshold_source"]
        if not source.startswith("default"):
            source = f"{source} ({alert.get('rule')}, fpr {alert.get('fpr')})"
        return float(alert["threshold"]), source

    # ------------------------------------------------------------------ time features

    def default_duration(self) -> tuple[float, str]:
        if self.options.duration_s is not None:
            return float(self.options.duration_s), "--duration-s"
        return float(self.model_cfg["nominal_horizon_s"]), "the model's nominal_horizon_s"

    def time_note(self) -> str:
        rule = self.time_rule
        if rule == "seconds":
            return "seconds since the episode start (the tick's timestamp)"
        if rule == "horizon":
            return (
                f"(seconds, seconds / {self.model_cfg['nominal_horizon_s']} s nominal horizon), "
                "from the tick's timestamp"
            )
        d, source = self.default_duration()
        return (
            "(seconds, seconds / episode length): the model was trained with each episode's "
            "true length, which a live robot does not know; the session's first tick may send "
            f"episode_duration_s, else {d:g} s ({source}) is used"
        )

    def _time(self, t: float, duration: float | None) -> np.ndarray:
        if self.time_rule == "seconds":
            return np.array([t], np.float32)
        if self.time_rule == "horizon":
            return np.array([t, t / float(self.model_cfg["nominal_horizon_s"])], np.float32)
        return np.array([t, t / max(duration, 1e-6)], np.float32)

    # --------------------------------------------------------------------- protocol

    def new_session(self) -> Session:
        return Session(next(self._ids), self.seq_len)

    def metadata(self, session: Session) -> dict[str, Any]:
        c = self.config
        return {
            "type": "metadata",
            "protocol": PROTOCOL,
            "protocol_version": PROTOCOL_VERSION,
            "session": session.id,
            # which server process took the session (several may share one port: --reuse-port)
            "worker_pid": os.getpid(),
            "cameras": list(self.cameras),
            "image": "uint8 [H, W, 3] RGB per camera",
            "views": c["views"],
            "state_key": c["state_key"],
            "state_dim": self.state_dim,
            "seq_len": self.seq_len,
            "stride_s": self.stride_s,
            "time_features": self.time_rule,
            "time_note": self.time_note(),
            "default_duration_s": self.spec.default_duration_s,
            "threshold": self.threshold,
            "threshold_source": self.threshold_source,
            "sustain": self.sustain,
            "alert_rule": f"p_fail >= threshold for {self.sustain} tick(s) in a row",
            "encoder": encoder_provenance(self.encoder.info.to_json()),
            "store_encoder": c["encoder_provenance"],
            "compute": self.encoder.info.compute_dtype,
            "device": str(self.device),
            "members": len(c["members"]),
            "max_message_bytes": self.options.max_message_bytes,
        }

    def handle(self, session: Session, data: bytes) -> dict[str, Any]:
        """One request's reply; never raises (an unexpected failure is an error reply too)."""
        t0 = time.perf_counter()
        try:
            try:
                message = unpack(data)
            except Exception as e:  # msgpack and the array hook raise many kinds
                detail = str(e) or type(e).__name__  # msgpack's StackError says nothing
                raise BadRequest(f"malformed message: not msgpack-numpy ({detail})") from None
            t_unpack = time.perf_counter()
            return self._request(session, message, t0, t_unpack)
        except BadRequest as e:
            return {"type": "error", "error": str(e), "session": session.id}
        except Exception as e:  # keep serving; the traceback goes to the log
            log.error("session %d: %s", session.id, traceback.format_exc())
            return {
                "type": "error",
                "error": f"internal error: {type(e).__name__}: {e}",
                "session": session.id,
            }

    def _request(
        self, session: Session, message: Any, t0: float, t_unpack: float
    ) -> dict[str, Any]:
        kind, reset = request_kind(message)
        if kind == "reset":
            session.reset()
            return {"type": "reset", "session": session.id}
        # Everything checked before the session is touched: a bad tick leaves it as it was.
        tick = check_tick(message, self.spec, session, reset)
        return self._tick(session, tick, t0, t_unpack)

    @torch.inference_mode()
    def _tick(self, session: Session, tick: Tick, t0: float, t_unpack: float) -> dict[str, Any]:
        dev = self.device
        frames = {
            c: torch.from_numpy(tick.images[c].copy())[None].to(dev, non_blocking=True)
            for c in self.cameras
        }
        state = torch.from_numpy(tick.state).to(dev)
        tfeat = torch.from_numpy(self._time(tick.t, tick.duration)).to(dev)
        _sync(dev)
        t_upload = time.perf_counter()
        feats = self.encoder.encode(frames)[0]  # [V * d], stays on the device
        if self.features_dtype is not None:  # as stored for training (float16 by default)
            feats = feats.to(self.features_dtype).to(feats.dtype)
        _sync(dev)
        t_encode = time.perf_counter()
        # The window with this tick appended, the session untouched until the head has answered:
        # a failure here (out of memory beside the policy, say) leaves it as it was.
        past = ((), (), ()) if tick.fresh else (session.feats, session.states, session.times)
        window = tuple(
            session.window(p, x) for p, x in zip(past, (feats, state, tfeat), strict=True)
        )
        with _full_float32(dev):
            v_mc, v_bin = self.model(*window)
        probs = torch.stack([torch.sigmoid(v_mc), torch.sigmoid(v_bin)]).reshape(2, -1).cpu()
        t_head = time.perf_counter()
        # Training's windows are `stride_s` apart; a tick much nearer or farther from the last
        # one gives a window the model never saw. Said in the reply, not refused.
        gap = None if tick.fresh or session.last_t is None else tick.t - session.last_t
        off_stride = gap is not None and abs(gap - self.stride_s) > 0.25 * self.stride_s
        if tick.fresh:
            session.reset()
            session.duration_s = tick.duration
        session.feats.append(feats)
        session.states.append(state)
        session.times.append(tfeat)
        session.shapes = tick.shapes
        session.images = (
            {c: tick.images[c] for c in self.cameras} if self.keep_images else None
        )  # the client's dict may hold more: only the cameras, only for a monitor
        session.tick += 1
        session.total_ticks += 1
        session.last_t = tick.t
        mc, binary = probs.numpy().astype(np.float64)
        p_fail = 1.0 - float(binary.mean())
        above = p_fail >= self.threshold
        session.above_run = session.above_run + 1 if above else 0
        reply = {
            "type": "value",
            "session": session.id,
            "tick": session.tick - 1,
            "timestamp": tick.t,
            "v_mc": float(mc.mean()),
            "v_bin": float(binary.mean()),
            "p_fail": p_fail,
            # The evaluated rule: at or above the threshold for `sustain` ticks in a row.
            "alert": bool(session.above_run >= self.sustain),
            "above_threshold": bool(above),
            "threshold": self.threshold,
            "sustain": self.sustain,
            "window": min(session.tick, self.seq_len),
            "off_stride": bool(off_stride),
            "timing_ms": {
                "unpack": 1e3 * (t_unpack - t0),
                "upload": 1e3 * (t_upload - t_unpack),
                "encode": 1e3 * (t_encode - t_upload),
                "head": 1e3 * (t_head - t_encode),
                "total": 1e3 * (t_head - t0),
            },
        }
        if len(mc) > 1:
            reply["members"] = {"v_mc": mc.tolist(), "p_fail": (1.0 - binary).tolist()}
        return reply


# --------------------------------------------------------------------------------- monitor

WEB = Path(__file__).with_name("web")  # the monitor page: plain HTML, CSS and JS, no build step
MONITOR_ASSETS = {  # what GET /monitor/NAME serves (static code, no data: no key needed)
    "monitor.js": "text/javascript; charset=utf-8",
    "monitor.css": "text/css; charset=utf-8",
}
MONITOR_WINDOW_S = 60.0  # the curves' span, by the server's clock
MONITOR_MAX_POINTS = 1200  # per session: a minute at 20 Hz, the remote rate limit
MONITOR_PUSH_HZ = 4.0  # snapshots a second to each monitor
MONITOR_PUSH_POINTS = 2000  # points in one pushed message at most (a first full state in chunks)
MONITOR_MAX = 8  # monitor connections at once (they are not sessions: max_sessions is theirs)
MONITOR_SEND_TIMEOUT_S = 5.0  # a monitor that takes longer to take one snapshot is closed (1008)
MONITOR_SNDBUF = 256 << 10  # a monitor socket's kernel send buffer: what a frozen page can hold
MONITOR_MAX_MESSAGE = 1024  # a monitor only listens: a larger message closes it (1009)
SNAPSHOT_REUSE_S = 0.25  # GET /monitor/snapshot reuses a snapshot this young
THUMB_WIDTH = 160  # px, the camera thumbnails' width at most
THUMB_EVERY_S = 0.5  # a session's thumbnails are remade at most this often, for all monitors
CLOSED_KEEP_S = 60.0  # a closed session stays on the page (greyed) this long ...
CLOSED_KEEP = 4  # ... the latest few of them, and only those that answered a tick


def _finite(x: Any) -> float | None:
    """A float for JSON: NaN and infinities (which JSON has not) become null."""
    x = float(x)
    return x if np.isfinite(x) else None


@dataclass
class Trace:
    """What the monitor shows of one session; touched only by the event loop.

    A point per answered tick, `POINT_FIELDS`: `wall` is the server's clock (time.time()) when
    the request's last byte was read off the socket; `latency_ms` from then to its answer being
    ready, the wait for the critic's thread behind other sessions' ticks included; `late`: that
    latency exceeded the export's stride (the client's next tick was due before this answer);
    `fresh`: the tick started an episode. `missed` counts the ticks the client did not send, by
    the session's own timestamps: between two answered ticks of an episode `gap` s apart,
    round(gap / stride) - 1 ticks, less the requests between them that got an error reply (those
    count as errors). `late`, `missed` and `errors` count over the session's life."""

    id: int
    peer: str
    opened: float
    points: deque = field(default_factory=lambda: deque(maxlen=MONITOR_MAX_POINTS))
    n: int = 0  # points ever recorded (a monitor's cursor)
    late: int = 0
    missed: int = 0
    errors: int = 0
    alert: bool = False  # the server's latest alert (a reset clears it)
    last_t: float | None = None  # the previous answered tick's timestamp in this episode
    errors_since: int = 0  # error replies since the previous answered tick
    closed: float | None = None
    session: Session | None = None  # dropped on close; the thumbnails stay
    thumbs: dict[str, str] = field(default_factory=dict)  # camera -> JPEG data URL
    thumbs_seq: int = 0
    thumbs_of: Any = None  # the images dict the thumbnails were made from
    thumbs_at: float = -1e9
    thumbs_busy: bool = False

    def record(self, reply: dict[str, Any], wall: float, arrival: float, stride_s: float) -> None:
        latency = time.perf_counter() - arrival
        late = latency > stride_s
        fresh = reply["tick"] == 0
        t = float(reply["timestamp"])
        if not fresh and self.last_t is not None and stride_s > 0:
            gap = round((t - self.last_t) / stride_s) - 1
            self.missed += max(0, gap - self.errors_since)
        self.last_t, self.errors_since = t, 0
        self.late += late
        self.n += 1
        self.alert = bool(reply["alert"])
        self.points.append(
            (self.n, wall, _finite(t), reply["tick"], _finite(reply["v_mc"]),
             _finite(reply["p_fail"]), self.alert, bool(reply["above_threshold"]),
             1e3 * latency, late, fresh)
        )  # fmt: skip
        while self.points and self.points[0][1] < wall - MONITOR_WINDOW_S:
            self.points.popleft()

    def error(self) -> None:
        self.errors += 1
        self.errors_since += 1

    def reset(self) -> None:
        """A reset request: the episode (and its alert) ended."""
        self.alert, self.last_t, self.errors_since = False, None, 0


POINT_FIELDS = (
    "n", "wall", "timestamp", "tick", "v_mc", "p_fail", "alert", "above_threshold",
    "latency_ms", "late", "fresh",
)  # fmt: skip


def thumbnail(image: np.ndarray, width: int = THUMB_WIDTH) -> str:
    """A camera frame as a JPEG data URL at most `width` px wide (the thumbnails' thread): an
    integer box reduction first (cheap), then a resample of the small image."""
    from PIL import Image

    img = Image.fromarray(np.ascontiguousarray(image))
    factor = img.width // (2 * width)
    if factor >= 2:
        img = img.reduce(factor)
    if img.width > width:
        img = img.resize((width, max(1, round(img.height * width / img.width))), Image.BILINEAR)
    buf = io.BytesIO()
    img.save(buf, "JPEG", quality=75)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _response(status: HTTPStatus, body: bytes, content_type: str, **extra: str):
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    headers = Headers(
        [
            ("Content-Type", content_type),
            ("Content-Length", str(len(body))),
            ("Cache-Control", "no-store"),
            ("X-Content-Type-Options", "nosniff"),
            ("Connection", "close"),
            *extra.items(),
        ]
    )
    return Response(status.value, status.phrase, headers, body)


def normal_origin(origin: str) -> str:
    """An origin as compared: scheme and host in lower case, no trailing slash (a browser sends
    `http://localhost:3000`; a user may type `HTTP://LocalHost:3000/`)."""
    return origin.strip().rstrip("/").lower()


def _host_name(netloc: str | None) -> str | None:
    """The host of a Host header (or an address's netloc), without the port and brackets."""
    if not netloc:
        return None
    netloc = netloc.strip().lower()
    if netloc.startswith("["):
        end = netloc.find("]")
        return netloc[1:end] if end > 0 else None
    if netloc.count(":") == 1:
        netloc = netloc.split(":")[0]
    return netloc.rstrip(".") or None


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def query_token(query: str) -> str | None:
    """`token` of a query string, percent-decoded; a '+' stays a '+' (parse_qs makes it a
    space: base64 keys have them)."""
    token = None
    for part in query.split("&"):
        name, _, value = part.partition("=")
        if name == "token":
            token = unquote(value)
    return token


def usable_host(host: str) -> str:
    """An address for a URL a browser can open, of what the server listens on: the loopback
    address for a wildcard, IPv6 in brackets."""
    name = host.strip("[]")
    if name in ("", "0.0.0.0"):
        return "127.0.0.1"
    if name == "::":
        return "[::1]"
    return f"[{name}]" if ":" in name else name


def _arrivals_connection():
    """websockets' server connection, noting when each data message's last frame was read off
    the socket (before it waits in the connection's queue): the earliest the server sees it."""
    from websockets.asyncio.server import ServerConnection
    from websockets.frames import DATA_OPCODES

    class Connection(ServerConnection):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            self.arrivals: deque[tuple[float, float]] = deque()

        def process_event(self, event) -> None:
            if getattr(event, "fin", False) and getattr(event, "opcode", None) in DATA_OPCODES:
                self.arrivals.append((time.time(), time.perf_counter()))
            super().process_event(event)

    return Connection


# ---------------------------------------------------------------------------------- server


class CriticServer:
    """The websocket server around a Critic: sessions, size limits, the health check, the
    monitor page."""

    def __init__(
        self,
        critic: Critic,
        host: str = "127.0.0.1",
        port: int = 8765,
        api_key: str | None = None,
        reuse_port: bool = False,
        allow_origins: tuple[str, ...] = (),
    ):
        """`api_key`: when set, a websocket must send the header `Authorization: Api-Key KEY`
        (what openpi's client sends) or is refused with 401; /healthz stays open. The monitor
        wants the key too, as that header or `?token=KEY` (a browser cannot set headers on a
        websocket).

        `allow_origins`: the web origins (`scheme://host[:port]`, as a browser sends them)
        whose pages may open a critic session. A browser sends `Origin` on every websocket
        and a websocket is not bound by the same-origin rule, so without this any page open in
        the operator's browser could open a session on a key-less loopback server and feed it
        frames or read its answers (cross-site websocket hijacking): a session whose upgrade
        carries an `Origin` not listed is refused with 403. Policy clients (openpi's, this
        project's `vfjax.client`) send no `Origin` and are not affected; the monitor page has
        its own rule (`_foreign`)."""
        self.critic, self.host, self.port, self.api_key = critic, host, port, api_key
        self.allow_origins = frozenset(normal_origin(o) for o in allow_origins)
        # SO_REUSEPORT: several server processes on one port, the kernel handing each new
        # connection to one of them (a session stays with the process that accepted it)
        self.reuse_port = reuse_port
        self.sessions: dict[int, Session] = {}
        self.traces: dict[int, Trace] = {}  # the monitor's view: live sessions, recent closed
        self._encoder_line = encoder_provenance(critic.encoder.info.to_json())
        self.monitors = 0
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="critic")
        # Snapshot JSON, and thumbnails on a thread of their own: never on the critic's thread,
        # never on the event loop.
        self._monitor_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="monitor")
        self._thumb_executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="thumbs")
        self._snapshot_cache: tuple[float, asyncio.Future] | None = None
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    # ------------------------------------------------------------------------ HTTP

    async def _process_request(self, connection, request):
        url = urlsplit(request.path)
        if url.path == "/healthz":
            body = {"status": "ok", "sessions": len(self.sessions), "protocol": PROTOCOL}
            return connection.respond(HTTPStatus.OK, json.dumps(body) + "\n")
        if url.path == "/monitor" or url.path.startswith("/monitor/"):
            return await self._monitor_request(connection, request, url)
        origin = request.headers.get("Origin")
        if origin is not None and normal_origin(origin) not in self.allow_origins:
            log.info("refused a critic session from origin %r", origin)
            return connection.respond(
                HTTPStatus.FORBIDDEN,
                f"Forbidden: a page of origin {origin!r} may not open a critic session; "
                "start the server with --allow-origin ORIGIN to let it\n",
            )
        if self.api_key is not None:
            if not key_matches(request.headers.get(HEADER), self.api_key):
                log.info("refused a connection without the API key")
                return connection.respond(HTTPStatus.UNAUTHORIZED, "Unauthorized\n")
        return None

    def _trusted_host(self, name: str | None) -> bool:
        """A name a DNS-rebinding page cannot make its own: localhost, an IP literal (loopback
        ones included) or the --host name."""
        if name is None:
            return False
        return name == "localhost" or _is_ip(name) or name == _host_name(self.host)

    def _foreign(self, request) -> str | None:
        """Why a /monitor request is refused (403), else None. A page of another site open in
        the operator's browser may not read the monitor: neither through a name of its own that
        resolves to this server (DNS rebinding: its requests carry Host: its-name) nor from its
        own origin (a websocket is not bound by the same-origin rule)."""
        host = request.headers.get("Host")
        if not self._trusted_host(_host_name(host)):
            log.info("refused a monitor request for host %r", host)
            return (
                f"Forbidden: host {host!r}; open the monitor at localhost, an IP address or "
                f"the --host name ({self.host})\n"
            )
        origin = request.headers.get("Origin")
        if origin is not None and not self._trusted_host(urlsplit(origin).hostname):
            log.info("refused a monitor request from origin %r", origin)
            return f"Forbidden: a page of origin {origin!r} may not read the monitor\n"
        return None

    async def _monitor_request(self, connection, request, url):
        name = url.path.removeprefix("/monitor").removeprefix("/")
        reason = self._foreign(request)
        if reason is not None:
            return connection.respond(HTTPStatus.FORBIDDEN, reason)
        if name in MONITOR_ASSETS:
            return _response(HTTPStatus.OK, (WEB / name).read_bytes(), MONITOR_ASSETS[name])
        if name not in ("", "ws", "snapshot"):
            return connection.respond(HTTPStatus.NOT_FOUND, f"no {url.path} here; see /monitor\n")
        header, token = request.headers.get(HEADER), query_token(url.query)
        if self.api_key is not None:
            sent = header or (None if token is None else f"Api-Key {token}")
            if not key_matches(sent, self.api_key):
                log.info("refused a monitor without the API key")
                return connection.respond(
                    HTTPStatus.UNAUTHORIZED,
                    "Unauthorized: this server has an API key; open /monitor?token=KEY "
                    "(KEY percent-encoded)\n",
                )
        if name == "ws":
            return None  # the handshake goes on; _handler knows it by its path
        if name == "snapshot":
            body = await self._snapshot_json()
            return _response(HTTPStatus.OK, body, "application/json")
        page = (WEB / "monitor.html").read_bytes()
        if self.api_key is not None and token is None:
            # Let in by the header alone (a proxy adds it): the page's websocket, which cannot
            # send headers, gets the key from the page.
            meta = f'<meta name="vf-token" content="{html.escape(self.api_key, quote=True)}">'
            page = page.replace(b"<!--vf-token-->", meta.encode())
        return _response(
            HTTPStatus.OK,
            page,
            "text/html; charset=utf-8",
            **{
                "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; "
                "connect-src 'self'; frame-ancestors 'none'",
                "Referrer-Policy": "no-referrer",  # the token may be in the page's address
            },
        )

    async def _snapshot_json(self) -> bytes:
        """GET /monitor/snapshot's body: made on the monitor's thread (not the event loop), and
        one made less than SNAPSHOT_REUSE_S ago (or being made) is reused."""
        now = time.monotonic()
        cached = self._snapshot_cache
        if cached is None or now - cached[0] > SNAPSHOT_REUSE_S:
            message = self._snapshot({}, thumbs=False, budget=None)  # copies of the deques only
            future = asyncio.get_running_loop().run_in_executor(
                self._monitor_executor, lambda: (_dumps(message) + "\n").encode()
            )
            cached = self._snapshot_cache = (now, future)
        return await asyncio.shield(cached[1])

    # --------------------------------------------------------------------- monitor

    def _forget_closed(self) -> None:
        now = time.time()
        closed = sorted(
            (t for t in self.traces.values() if t.closed is not None),
            key=lambda t: t.closed,
            reverse=True,
        )
        for k, t in enumerate(closed):
            if k >= CLOSED_KEEP or t.n == 0 or t.closed < now - CLOSED_KEEP_S:
                del self.traces[t.id]

    def _snapshot(
        self,
        sent: dict[int, tuple[int, int]],
        thumbs: bool = True,
        budget: int | None = MONITOR_PUSH_POINTS,
    ) -> dict[str, Any]:
        """The monitor's message (on the event loop: copies of tuples only). `sent` is one
        monitor's cursor, session -> (last point n, thumbnails) it has had; a session it has not
        seen (or has fallen out of the minute) starts over (`"full": true`: these points replace
        the page's), the others get the points after their cursor. At most `budget` points in
        all (None: every point): a session's history comes in chunks over several messages."""
        self._forget_closed()
        c = self.critic
        out = []
        for t in self.traces.values():
            n_sent, thumbs_sent = sent.get(t.id, (None, -1))
            first = t.points[0][0] if t.points else t.n + 1  # n of the oldest point held
            full = n_sent is None or first > n_sent + 1
            if full:
                n_sent = first - 1
            want = t.n - n_sent
            take = want if budget is None else min(want, budget)
            if take == want:  # read from the right end: no walk of the minute
                points = list(itertools.islice(reversed(t.points), take))[::-1]
            else:  # n is consecutive in the deque: the first `take` after the cursor
                start = n_sent + 1 - first
                points = list(itertools.islice(t.points, start, start + take))
            if budget is not None:
                budget -= take
            entry = {
                "id": t.id, "peer": t.peer, "opened": t.opened, "closed": t.closed,
                "ticks": t.n, "late": t.late, "missed": t.missed, "errors": t.errors,
                "alert": t.alert, "full": full, "points": points,
            }  # fmt: skip
            if thumbs and t.thumbs_seq != thumbs_sent:
                entry["thumbs"] = dict(t.thumbs)
            sent[t.id] = (n_sent + take, t.thumbs_seq if thumbs else thumbs_sent)
            out.append(entry)
        for sid in set(sent) - set(self.traces):
            del sent[sid]
        server = {
            "threshold": c.threshold, "threshold_source": c.threshold_source,
            "sustain": c.sustain, "stride_s": c.stride_s, "cameras": list(c.cameras),
            "encoder": self._encoder_line,
            "sessions": len(self.sessions), "monitors": self.monitors,
            "late_rule": f"answered more than one stride ({c.stride_s:g} s) after its request "
            "was read",
            "missed_rule": "ticks the client did not send, by its timestamps "
            "(a gap of k strides: k - 1)",
            "counts": "since the session opened",
        }  # fmt: skip
        return {
            "type": "snapshot",
            "now": time.time(),
            "window_s": MONITOR_WINDOW_S,
            "fields": POINT_FIELDS,
            "server": server,
            "sessions": out,
        }

    def _refresh_thumbnails(self) -> None:
        """Start remaking the thumbnails of sessions with new frames, on the thumbnails' thread;
        at most one job per session at a time, every THUMB_EVERY_S at most."""
        loop, now = asyncio.get_running_loop(), time.monotonic()
        for t in self.traces.values():
            s = t.session
            images = None if s is None else s.images  # one reference, read once
            if images is None or images is t.thumbs_of or t.thumbs_busy:
                continue
            if now - t.thumbs_at < THUMB_EVERY_S:
                continue
            t.thumbs_busy, t.thumbs_at = True, now
            job = loop.run_in_executor(
                self._thumb_executor, lambda f=images: {c: thumbnail(x) for c, x in f.items()}
            )

            def done(fut, t=t, images=images):
                t.thumbs_busy = False
                if fut.cancelled() or fut.exception() is not None:
                    if not fut.cancelled():
                        log.warning("monitor thumbnail failed: %r", fut.exception())
                    return
                t.thumbs, t.thumbs_seq = fut.result(), t.thumbs_seq + 1
                # A session closed meanwhile keeps its last thumbnails, not its frames.
                t.thumbs_of = images if t.session is not None else None

            job.add_done_callback(done)

    def _monitors_changed(self, delta: int) -> None:
        self.monitors += delta
        self.critic.keep_images = self.monitors > 0
        if not self.monitors:  # nobody looks: no frames held
            for s in self.sessions.values():
                s.images = None
            for t in self.traces.values():
                t.thumbs_of = None

    async def _drop(self, ws, code: int, reason: str) -> None:
        """Close a monitor; one that does not answer the close within a second is cut off."""
        with contextlib.suppress(Exception):
            await asyncio.wait_for(ws.close(code, reason), 1.0)
        ws.transport.abort()

    async def _monitor_reader(self, ws) -> None:
        """A monitor only listens: any message it sends closes it (1003)."""
        from websockets.exceptions import ConnectionClosed

        with contextlib.suppress(ConnectionClosed):
            async for _ in ws:
                log.info("monitor %s sent a message: closed", ws.remote_address)
                await self._drop(ws, 1003, "a monitor only listens")
                return

    async def _monitor(self, ws) -> None:
        """One monitor page: a snapshot every 1 / MONITOR_PUSH_HZ s until it goes away; one that
        takes more than MONITOR_SEND_TIMEOUT_S to take a snapshot is closed (1008)."""
        from websockets.exceptions import ConnectionClosed

        if self.monitors >= MONITOR_MAX:
            await self._drop(ws, 1013, "too many monitors")
            return
        ws.protocol.max_message_size = MONITOR_MAX_MESSAGE
        sock = ws.transport.get_extra_info("socket")
        if sock is not None and MONITOR_SNDBUF:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, MONITOR_SNDBUF)
        self._monitors_changed(+1)
        loop, sent = asyncio.get_running_loop(), {}
        reader = asyncio.create_task(self._monitor_reader(ws))
        log.info("monitor opened from %s", ws.remote_address)
        try:
            while not reader.done():
                self._refresh_thumbnails()
                message = self._snapshot(sent)
                text = await loop.run_in_executor(self._monitor_executor, _dumps, message)
                try:
                    await asyncio.wait_for(ws.send(text), MONITOR_SEND_TIMEOUT_S)
                except TimeoutError:
                    log.warning("monitor %s too slow: closed", ws.remote_address)
                    await self._drop(ws, 1008, "too slow")
                    break
                await asyncio.sleep(1.0 / MONITOR_PUSH_HZ)
        except ConnectionClosed:
            pass
        finally:
            reader.cancel()
            self._monitors_changed(-1)
            log.info("monitor closed")

    # --------------------------------------------------------------------- sessions

    async def _handler(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        if urlsplit(ws.request.path).path == "/monitor/ws":
            return await self._monitor(ws)
        limit = self.critic.options.max_message_bytes
        if len(self.sessions) >= self.critic.options.max_sessions:
            await ws.send(pack({"type": "error", "error": "too many sessions; try again later"}))
            await ws.close(1013, "too many sessions")
            return
        session = self.critic.new_session()
        self.sessions[session.id] = session
        peer = ws.remote_address
        trace = Trace(session.id, f"{peer[0]}:{peer[1]}" if peer else "?", time.time())
        trace.session = session
        self.traces[session.id] = trace
        log.info("session %d opened from %s", session.id, peer)
        loop = asyncio.get_running_loop()
        stride = self.critic.stride_s
        arrivals = getattr(ws, "arrivals", None)
        # A token bucket per connection: `rate` tokens a second, at most max(1, rate) saved up
        # (a second's worth of burst); a request without a token is refused at once.
        rate = self.critic.options.max_rate_hz
        tokens, last = max(1.0, rate), time.monotonic()
        try:
            await ws.send(pack(self.critic.metadata(session)))
            async for message in ws:
                # When its last byte was read off the socket (before any wait in the queue).
                wall, arrival = (
                    arrivals.popleft() if arrivals else (time.time(), time.perf_counter())
                )
                now = time.monotonic()
                tokens, last = min(max(1.0, rate), tokens + (now - last) * rate), now
                limited = rate > 0 and tokens < 1.0
                if not limited:
                    tokens -= 1.0
                if limited:
                    reply = {
                        "type": "error",
                        "error": f"over the server's rate limit of {rate:g} requests per second",
                    }
                elif isinstance(message, str):
                    reply = {"type": "error", "error": "text message: send binary msgpack"}
                elif len(message) > limit:
                    reply = {
                        "type": "error",
                        "error": f"message of {len(message)} bytes is over the server's limit "
                        f"of {limit} bytes",
                    }
                else:
                    reply = await loop.run_in_executor(
                        self._executor, self.critic.handle, session, message
                    )
                if reply["type"] == "value":
                    trace.record(reply, wall, arrival, stride)
                elif reply["type"] == "reset":
                    trace.reset()
                elif reply["type"] == "error":
                    trace.error()
                await ws.send(pack(reply))
        except ConnectionClosed:
            pass
        finally:
            self.sessions.pop(session.id, None)
            session.images = None
            trace.closed, trace.session, trace.thumbs_of = time.time(), None, None
            self._forget_closed()
            log.info("session %d closed after %d ticks", session.id, session.total_ticks)

    async def serve(self) -> None:
        """Serve until `stop()` (or forever)."""

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        limit = self.critic.options.max_message_bytes
        # In the main thread (`vf serve`), Ctrl-C and SIGTERM stop the server through the loop's
        # own handlers, which wake the loop whichever thread the signal lands on; asyncio.run's
        # SIGINT handler runs only when the main thread next runs Python, which an idle loop
        # blocked in epoll does not do if another thread took the signal (a `vf serve` was once
        # seen not to stop within 60 s of a SIGINT). SIGTERM now closes sessions as Ctrl-C does.
        signals = ()
        if threading.current_thread() is threading.main_thread():
            signals = (signal.SIGINT, signal.SIGTERM)
            for sig in signals:
                self._loop.add_signal_handler(sig, self._stop.set)
        try:
            await self._serve(limit)
        finally:
            for sig in signals:
                self._loop.remove_signal_handler(sig)

    async def _serve(self, limit: int) -> None:
        from websockets.asyncio.server import serve

        async with serve(
            self._handler,
            self.host,
            self.port,
            process_request=self._process_request,
            create_connection=_arrivals_connection(),
            # Above this the websocket layer itself closes the connection (1009); between the
            # server's limit and this, the session gets an error reply and goes on.
            max_size=4 * limit,
            # A policy client waits for each answer: a short queue per connection bounds the
            # memory a flood of large messages can hold (websockets' default is 16).
            max_queue=4,
            compression=None,
            reuse_port=self.reuse_port or None,
        ) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    def start_in_thread(self) -> int:
        """Run the server on a background thread; returns the port once it listens."""

        def main():
            try:
                asyncio.run(self.serve())
            except BaseException as e:
                self._error = e
                self._ready.set()

        self._thread = threading.Thread(target=main, name="critic-server", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            raise self._error
        return self.port

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(timeout=30)
        self._executor.shutdown(wait=True)
        self._monitor_executor.shutdown(wait=True)
        self._thumb_executor.shutdown(wait=True)


def _dumps(message: dict[str, Any]) -> str:
    """Strict JSON (NaN is not JSON: the points' floats are made finite or null first). A
    snapshot's sessions are encoded one at a time: json holds the GIL while it encodes, and a
    whole snapshot of many sessions would hold it for 100 ms, the event loop's thread waiting."""

    def dumps(x):
        return json.dumps(x, allow_nan=False, separators=(",", ":"))

    sessions = message.get("sessions")
    if not sessions:
        return dumps(message)
    head = dumps(dict(message, sessions=[]))  # "sessions" is the last key: ...,"sessions":[]}
    assert head.endswith('"sessions":[]}')
    return head[:-2] + ",".join(dumps(e) for e in sessions) + "]}"
