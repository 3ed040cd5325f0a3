"""The live critic server: an exported ValueFormer and its DINOv3 encoder behind a websocket.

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
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import logging
import threading
import time
import traceback
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from http import HTTPStatus
from pathlib import Path
from typing import Any

import numpy as np
import torch

from features.dinov3 import ViewEncoder, load_model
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
) -> ViewEncoder:
    """The encoder the export's feature store was made with, at its resolution and views.

    Without `weights` the export must record a random-initialised encoder, rebuilt from its seed
    (tests and demos). With weights, their digest must match the store's unless
    `allow_other_encoder`: features of another encoder would make the critic's answers meaningless.
    """
    enc = config["encoder"]
    size = size or enc.get("size")
    if size is None:
        raise ExportError("the export's encoder has no named size; pass --encoder vit-s16/b16/l16")
    if enc.get("size") and size != enc["size"] and not allow_other_encoder:
        raise ExportError(
            f"--encoder-size {size}, but the feature store was encoded with {enc['name']} "
            f"({encoder_provenance(enc)})"
        )
    if weights is None:
        if not enc.get("random_init"):
            raise ExportError(
                f"the export's features come from {encoder_provenance(enc)}; pass --encoder-weights "
                "with those weights"
            )
        model, info = load_model(None, size=size, random_init=True, seed=int(enc.get("seed") or 0))
    else:
        model, info = load_model(Path(weights), size=size)
        want = enc.get("weights_sha256")
        if want != info["weights_sha256"] and not allow_other_encoder:
            raise ExportError(
                f"--encoder-weights {weights} (sha256 {info['weights_sha256'][:12]}...) are not the "
                f"weights the feature store was made with ({encoder_provenance(enc)}); pass "
                "--allow-other-encoder to serve anyway"
            )
    if model.config.hidden_size != config["view_dim"]:
        raise ExportError(
            f"the encoder gives {model.config.hidden_size}-dim CLS tokens, the model expects "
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


# ---------------------------------------------------------------------------------- server


class CriticServer:
    """The websocket server around a Critic: sessions, size limits, the health check."""

    def __init__(
        self, critic: Critic, host: str = "127.0.0.1", port: int = 8765, api_key: str | None = None
    ):
        """`api_key`: when set, a websocket must send the header `Authorization: Api-Key KEY`
        (what openpi's client sends) or is refused with 401; /healthz stays open."""
        self.critic, self.host, self.port, self.api_key = critic, host, port, api_key
        self.sessions: dict[int, Session] = {}
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="critic")
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    def _process_request(self, connection, request):
        if request.path == "/healthz":
            body = {"status": "ok", "sessions": len(self.sessions), "protocol": PROTOCOL}
            return connection.respond(HTTPStatus.OK, json.dumps(body) + "\n")
        if self.api_key is not None:
            if not key_matches(request.headers.get(HEADER), self.api_key):
                log.info("refused a connection without the API key")
                return connection.respond(HTTPStatus.UNAUTHORIZED, "Unauthorized\n")
        return None

    async def _handler(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        limit = self.critic.options.max_message_bytes
        if len(self.sessions) >= self.critic.options.max_sessions:
            await ws.send(pack({"type": "error", "error": "too many sessions; try again later"}))
            await ws.close(1013, "too many sessions")
            return
        session = self.critic.new_session()
        self.sessions[session.id] = session
        log.info("session %d opened from %s", session.id, ws.remote_address)
        loop = asyncio.get_running_loop()
        # A token bucket per connection: `rate` tokens a second, at most max(1, rate) saved up
        # (a second's worth of burst); a request without a token is refused at once.
        rate = self.critic.options.max_rate_hz
        tokens, last = max(1.0, rate), time.monotonic()
        try:
            await ws.send(pack(self.critic.metadata(session)))
            async for message in ws:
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
                await ws.send(pack(reply))
        except ConnectionClosed:
            pass
        finally:
            self.sessions.pop(session.id, None)
            log.info("session %d closed after %d ticks", session.id, session.total_ticks)

    async def serve(self) -> None:
        """Serve until `stop()` (or forever)."""
        from websockets.asyncio.server import serve

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        limit = self.critic.options.max_message_bytes
        async with serve(
            self._handler,
            self.host,
            self.port,
            process_request=self._process_request,
            # Above this the websocket layer itself closes the connection (1009); between the
            # server's limit and this, the session gets an error reply and goes on.
            max_size=4 * limit,
            # A policy client waits for each answer: a short queue per connection bounds the
            # memory a flood of large messages can hold (websockets' default is 16).
            max_queue=4,
            compression=None,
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
