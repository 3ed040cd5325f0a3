"""A client of the live critic server (`vf serve`): msgpack-numpy messages over a websocket.

Imports only numpy, msgpack and websockets (and the standard library): a policy client adds it
without JAX, torch or the server's dependencies. The wire format is the one policy servers such
as openpi's use: every message is a msgpack map; numpy arrays travel as
`{"__ndarray__": True, "data": <bytes>, "dtype": <dtype.str>, "shape": [...]}`, numpy scalars as
`{"__npgeneric__": True, "data": <value>, "dtype": <dtype.str>}`.

On connect the server sends one metadata message (the cameras and state width it expects, the
stride, the threshold, the time-feature rule). Then each tick is one request and one reply:

    request  {"images": {camera: uint8 [H, W, 3]}, "state": float32 [state_dim],
              "timestamp": seconds since the episode start,
              optional "reset": true (a new episode starts with this tick),
              optional "episode_duration_s": nominal length (time_features "paper" only)}
    reply    {"type": "value", "v_mc", "v_bin", "p_fail", "alert", "threshold", "tick",
              "timestamp", "window", "timing_ms": {...}}
    or       {"type": "error", "error": "<what was wrong>"}  (the session goes on)

`{"reset": true}` alone starts a new episode without a tick. `GET /healthz` on the same port
answers 200 while the server runs. A server started with an API key wants the header
`Authorization: Api-Key KEY` on the websocket (`api_key=` or $VF_API_KEY); /healthz stays open.

    with CriticClient("ws://robot-gpu:8765") as critic:
        print(critic.get_server_metadata()["cameras"])
        answer = critic.infer(images, state, timestamp)
        answer = critic.infer({"images": images, "state": state, "timestamp": timestamp})

The calls are those of openpi's `WebsocketClientPolicy`: `get_server_metadata()`, `infer(obs)`
with the request as one observation dict, `reset()`; `infer(images, state, timestamp)` is the
same call with the parts named.
"""

from __future__ import annotations

import urllib.error
import urllib.request
from typing import Any

import numpy as np
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from vfjax.formats.auth import API_KEY_ENV, auth_headers, env_key
from vfjax.formats.errors import VfError
from vfjax.formats.wire import BadRequest, EpisodeState, TickSpec, advance, check_tick, pack, unpack


class CriticError(VfError, RuntimeError):
    """The server answered a request with an error (the session is still open)."""


class CriticClient:
    """One session with a critic server: its own rolling window, freed on close."""

    def __init__(
        self,
        uri: str = "ws://localhost:8765",
        *,
        timeout_s: float = 30.0,
        check: bool = False,
        api_key: str | None = None,
    ):
        """`check=True`: `infer` checks each tick against the server's metadata before sending
        it (the server's own rules, `vfjax.formats.wire.check_tick`) and raises CriticError
        without a round trip; the server checks every request either way. `api_key`: sent as
        `Authorization: Api-Key KEY`, as openpi's client sends it (default: $VF_API_KEY)."""
        self.uri = uri
        self.check = check
        self._timeout = timeout_s
        headers = auth_headers(api_key if api_key is not None else env_key())
        # No size limit here: the server's replies are small, its limit is its own.
        try:
            self._connection = connect(
                uri, max_size=None, compression=None, open_timeout=timeout_s,
                additional_headers=headers,
            )  # fmt: skip
        except InvalidStatus as e:
            if e.response.status_code == 401:
                raise CriticError(
                    f"{uri}: the server wants an API key (pass api_key, or set ${API_KEY_ENV})"
                ) from None
            raise
        self._ws = self._connection.__enter__()  # the context-manager form, on every version
        first = unpack(self._ws.recv(timeout=timeout_s))
        if isinstance(first, dict) and first.get("type") == "error":  # too many sessions, say
            self._connection.__exit__(None, None, None)
            raise CriticError(f"{uri}: {first.get('error', 'the server refused the session')}")
        self.metadata: dict[str, Any] = first
        self._spec = TickSpec.from_metadata(first) if check else None
        self._episode = EpisodeState()

    def send(self, message: dict[str, Any]) -> dict[str, Any]:
        """Send one request and return the reply as it came (errors included)."""
        return self.send_bytes(pack(message))

    def send_bytes(self, data: bytes) -> dict[str, Any]:
        """Send raw bytes as one binary message and return the reply."""
        self._ws.send(data)
        return unpack(self._ws.recv(timeout=self._timeout))

    def get_server_metadata(self) -> dict[str, Any]:
        """The metadata the server sent on connect (openpi's client call of the same name)."""
        return self.metadata

    def infer(
        self,
        images: dict[str, np.ndarray],
        state: np.ndarray | None = None,
        timestamp: float | None = None,
        *,
        reset: bool = False,
        episode_duration_s: float | None = None,
    ) -> dict[str, Any]:
        """One tick: the critic's answer for this observation; raises CriticError on an error.

        `infer(obs)`, openpi's shape: one dict with the request's keys (`images`, `state`,
        `timestamp`, optional `reset`, `episode_duration_s`)."""
        if state is None and timestamp is None and "state" in images:
            obs = images
            extra = set(obs) - {"images", "state", "timestamp", "reset", "episode_duration_s"}
            if extra or not {"images", "timestamp"} <= set(obs):
                raise CriticError(
                    "infer(obs): obs needs images, state and timestamp (and may have reset, "
                    f"episode_duration_s); got {', '.join(sorted(obs))}"
                )
            return self.infer(
                obs["images"], obs["state"], obs["timestamp"],
                reset=obs.get("reset", reset),
                episode_duration_s=obs.get("episode_duration_s", episode_duration_s),
            )  # fmt: skip
        if state is None or timestamp is None:
            raise CriticError("infer needs images, state and timestamp (or one observation dict)")
        message: dict[str, Any] = {
            "images": images,
            "state": np.asarray(state, np.float32),
            "timestamp": float(timestamp),
        }
        if not isinstance(reset, bool | np.bool_):  # the server's rule, before a round trip
            raise CriticError(f"not sent: reset must be true or false, got {reset!r}")
        if reset:
            message["reset"] = True
        if episode_duration_s is not None:
            message["episode_duration_s"] = float(episode_duration_s)
        tick = None
        if self._spec is not None:
            try:
                tick = check_tick(message, self._spec, self._episode, reset)
            except BadRequest as e:
                raise CriticError(f"not sent: {e}") from None
        reply = self.send(message)
        if reply.get("type") == "error":
            raise CriticError(reply["error"])
        if tick is not None:
            advance(self._episode, tick)
        return reply

    def reset(self) -> None:
        """Start a new episode: the next tick's window is its first frame alone, left-padded."""
        reply = self.send({"reset": True})
        if reply.get("type") == "error":
            raise CriticError(reply["error"])
        self._episode = EpisodeState()

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> CriticClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def health(uri: str, timeout_s: float = 5.0) -> bool:
    """Whether the server at `uri` (ws://host:port or http://host:port) answers its health check."""
    base = uri.replace("wss://", "https://").replace("ws://", "http://").rstrip("/")
    try:
        with urllib.request.urlopen(base + "/healthz", timeout=timeout_s) as response:
            return response.status == 200
    except (urllib.error.URLError, OSError):
        return False
