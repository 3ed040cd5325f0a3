"""The live critic under load and fuzz: K sessions at 2 Hz while the server is attacked.

A real `vf serve` process on loopback, and at once, for --duration-s:

- **load**: K well-formed sessions (their own process, so the attackers' Python work cannot
  slow them), each ticking at --rate-hz, staggered, in episodes of --episode-ticks ticks. A tick's
  reply is due before the session's next tick (the deadline, 1 / rate); each reply is checked
  (a value, the session's tick count, the timestamp echoed). Counted: served (on time), late
  (answered after the deadline), refused (an error reply or no reply);
- **fuzz**: --fuzzers connections, each a hypothesis rule-based state machine that mixes
  well-formed ticks with malformed msgpack, random msgpack objects, arrays whose header lies,
  wrong types, shapes and dtypes, NaN and infinite states and timestamps, empty, oversized and
  huge messages, text frames, duplicate, backwards and negative timestamps, images that change
  size mid-episode, and abrupt disconnects mid-frame (then a reconnect). Every reply is checked
  against a model of the session: a bad message gets an error that names the problem, a good
  tick a value with the right tick count; the health check answers after every step;
- **storm**: connections opened and dropped at --storm-hz on other connections, most without a
  close handshake, some mid-message, some never sending;
- **slow reader**: one client that sends ticks at 2 Hz and never reads a reply;

while the server's resident memory is sampled every second. At the end every connection is
closed and the server must report no session left. Prints the counts and the memory figures
(and writes them as JSON with --json); exits 1 if any check failed. The export is the paper's
architecture at the tiny config's size with random weights (`write_random_export`), or --export.
The server runs with one torch thread (OMP_NUM_THREADS=1, --server-threads): it shares the
CPU with the attacking processes, and torch's OpenMP threads on a CPU other work also uses stall
each other (docs/reliability.md).

    python experiments/stress_serve.py --sessions 2 --duration-s 600 --fuzzers 2 --seed 1  # long
    python experiments/stress_serve.py --sessions 2 --duration-s 15 --fuzzers 1 --storm-hz 2

docs/reliability.md records the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing as mp
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import traceback
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any, ClassVar

import hypothesis
import msgpack
import numpy as np
from hypothesis import HealthCheck, Phase, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, get_state_machine_test, invariant, rule
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from vfjax.client import CriticClient, CriticError, health
from vfjax.formats.wire import MAX_SIDE, MIN_SIDE, pack, unpack

CAMERA = "observation.images.cam_high"
STATE_DIM = 4
IMAGE = (48, 64)  # the well-formed sessions' camera frames, H x W
REPLY_TIMEOUT_S = 30.0  # a reply slower than this is a hung server, not a late tick


# ------------------------------------------------------------------------- the export


def write_random_export(out: Path, *, config: str = "tiny", resolution: int = 32) -> Path:
    """An export of the ValueFormer at `config`'s shapes with random weights, one camera
    (`CAMERA`, two views: whole and a crop), a random-initialised DINOv3 ViT-S/16 at
    `resolution` px: what the server runs is the real tick; only the numbers are meaningless."""
    import torch

    from features.dinov3 import load_model
    from features.model_torch import ValueFormerTorch
    from vfjax.config import get_config, override
    from vfjax.formats import atomic
    from vfjax.formats.export import (
        CONFIG_FILE,
        FORMAT,
        FORMAT_VERSION,
        TYPE,
        WEIGHTS_FILE,
        write_safetensors,
    )

    model, info = load_model(None, size="vit-s16", random_init=True, seed=0)
    d = model.config.hidden_size
    cfg = override(
        get_config(config),
        [f"model.view_dim={d}", "model.n_views=2", f"model.state_dim={STATE_DIM}"],
    ).model
    torch.manual_seed(0)
    head = ValueFormerTorch(vars(cfg)).eval()
    views = [
        {"name": "cam_high", "camera": CAMERA, "box": None},
        {"name": "cam_high_roi", "camera": CAMERA, "box": [0.3, 0.2, 0.7, 0.8]},
    ]
    encoder = {**info, "resolution": resolution, "patch_size": 16}
    out.mkdir(parents=True, exist_ok=True)
    write_safetensors(out / WEIGHTS_FILE, {k: v.numpy() for k, v in head.state_dict().items()})
    atomic.write_json(out / CONFIG_FILE, {
        "type": TYPE, "format": FORMAT, "format_version": FORMAT_VERSION, "model": vars(cfg),
        "time_features": cfg.time_features, "nominal_horizon_s": cfg.nominal_horizon_s,
        "stride_s": 0.5, "state_dim": STATE_DIM, "state_key": "observation.state",
        "views": views, "cameras": [CAMERA], "view_dim": d, "features_dtype": "float32",
        "encoder": encoder, "encoder_provenance": "random-initialised (stress test)",
        "alert": {"threshold": 0.5, "threshold_source": "default", "sustain_samples": 1},
        "ensemble": False, "members": [0],
    })  # fmt: skip
    return out


# ------------------------------------------------------------------------- the server


def rss_mb(pid: int) -> float:
    """Resident memory of a process in MiB (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


def free_port() -> int:
    """A TCP port of 127.0.0.1 that nothing listens on now (the kernel's pick)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def serve_process(
    export: Path,
    *args: str,
    log: Path,
    threads: int = 1,
    vf: str | None = None,
    timeout_s: float = 180,
    port: int | None = None,
    ready: Callable[[subprocess.Popen], bool] | None = None,
):
    """`vf serve EXPORT` on a loopback port as its own process, its output to the file `log` (a
    pipe nobody reads would fill and stall the server's logging), with `threads` torch CPU
    threads (OMP_NUM_THREADS; 0: torch's default, one per core); yields (uri, process) once it
    has started, and stops it with SIGINT (SIGKILL after 30 s).

    The port is a free one unless `port` is given (processes that share one with
    --reuse-port). Started means `ready(process)`, by default that the address answers its
    health check (on a shared port another process may answer it: say `ready` there)."""
    vf = vf or str(Path(sys.executable).parent / "vf")
    port = port or free_port()
    cmd = [vf, "serve", str(export), "--host", "127.0.0.1", "--port", str(port), *args]
    uri = f"ws://127.0.0.1:{port}"
    with open(log, "w") as out:
        env = dict(os.environ)
        if threads:  # the server shares its CPU with the attackers: one thread (docs)
            env["OMP_NUM_THREADS"] = str(threads)
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, text=True, env=env)
    started = ready or (lambda _: health(uri))
    try:
        deadline = time.monotonic() + timeout_s
        while not started(proc) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        if not started(proc):
            raise RuntimeError(f"vf serve did not start: {Path(log).read_text()[-2000:]}")
        yield uri, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def sessions_open(uri: str) -> int:
    import urllib.request

    url = uri.replace("ws://", "http://", 1) + "/healthz"
    with urllib.request.urlopen(url, timeout=5) as r:
        return int(json.loads(r.read())["sessions"])


# ---------------------------------------------------------------------- the load


def frames(seed: int, n: int = 4) -> list[dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [{CAMERA: rng.integers(0, 256, (*IMAGE, 3), np.uint8)} for _ in range(n)]


def load_sessions(
    uri: str,
    k: int,
    rate_hz: float,
    duration_s: float,
    episode_ticks: int,
    start: Callable[[], float] | None = None,
) -> dict[str, Any]:
    """K well-formed sessions on threads of this process, each ticking at rate_hz from the
    wall-clock time (time.time()) that `start()` returns once every session is connected (by
    default half a second later); counts and round trips in ms."""
    period = 1.0 / rate_hz
    lock = threading.Lock()
    out: dict[str, Any] = {
        "served": 0, "late": 0, "refused": 0, "problems": [], "rtt_ms": [], "tick_ms": []
    }  # fmt: skip

    clients: list[CriticClient | None] = []
    for i in range(k):
        try:
            clients.append(CriticClient(uri, timeout_s=REPLY_TIMEOUT_S))
        except Exception as e:
            clients.append(None)
            out["refused"] += int(duration_s * rate_hz)
            out["problems"].append(f"session {i}: could not connect: {e}")
    start_at = start() if start is not None else time.time() + 0.5

    n = int(duration_s * rate_hz)

    def one(i: int) -> None:
        counted = [0]  # this session's ticks counted so far
        try:
            ticks(i, counted)
        except Exception:
            with lock:
                out["problems"].append(f"session {i}: " + traceback.format_exc(limit=3))
        with lock:  # ticks never sent (the session ended early) are refused ticks
            out["refused"] += n - counted[0]

    def ticks(i: int, counted: list[int]) -> None:
        images = frames(i)
        state = np.zeros(STATE_DIM, np.float32)
        client = clients[i]
        if client is None:
            counted[0] = n  # counted as refused when it failed to connect
            return
        with client:
            first = start_at + i * period / k
            for j in range(n):
                due = first + j * period
                delay = due - time.time()
                if delay > 0:
                    time.sleep(delay)
                step = j % episode_ticks
                t0 = time.perf_counter()
                try:
                    reply = client.infer(
                        images[j % len(images)],
                        state + j,
                        step * period,
                        reset=step == 0 and j > 0,
                    )
                except (CriticError, TimeoutError, ConnectionClosed) as e:
                    counted[0] += 1
                    with lock:
                        out["refused"] += 1
                        out["problems"].append(f"session {i} tick {j}: {e}")
                    if not isinstance(e, CriticError):
                        return
                    continue
                counted[0] += 1
                rtt = time.perf_counter() - t0
                ok = reply.get("type") == "value" and reply.get("tick") == step
                ok = ok and math.isclose(reply.get("timestamp", -1), step * period)
                with lock:
                    out["rtt_ms"].append(1e3 * rtt)
                    out["tick_ms"].append(reply.get("timing_ms", {}).get("total", math.nan))
                    if not ok:
                        out["refused"] += 1
                        out["problems"].append(f"session {i} tick {j}: wrong reply {reply}")
                    elif time.time() > due + period:
                        out["late"] += 1
                    else:
                        out["served"] += 1

    threads = [threading.Thread(target=one, args=(i,), daemon=True) for i in range(k)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return out


def _load_main(queue, ready, go, start_at, *args) -> None:
    """The load process: connects, says it is ready, and starts when told (at start_at)."""

    def start() -> float:
        ready.set()
        go.wait()
        return start_at.value

    try:
        queue.put(load_sessions(*args, start=start))
    except BaseException:
        queue.put({"error": traceback.format_exc()})


# ---------------------------------------------------------------------- the fuzzer

INT64 = st.integers(-(2**63), 2**63 - 1)
NUMBERS = st.one_of(st.integers(-(2**63), 2**64 - 1), st.floats(allow_nan=True), st.booleans())
MSGPACK = st.recursive(
    st.none() | NUMBERS | st.text(max_size=20) | st.binary(max_size=64),
    lambda inner: (
        st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=12), inner, max_size=4)
    ),
    max_leaves=12,
)
ARRAY_FAULTS = ("too few bytes", "object dtype", "negative shape", "not bytes")
IMAGE_FAULTS = ("float32", "2-D", "4 channels", "too small", "too large", "list", "text")
STATE_FAULTS = ("NaN", "inf", "short", "long", "2-D", "text", "strings", "complex")
TIMESTAMP_FAULTS = ("duplicate", "backwards", "negative", "NaN", "inf", "text", "bool")
KEYS = st.sampled_from(["images", "state", "timestamp", "reset", "episode_duration_s", "x"])


class FuzzConnection(RuleBasedStateMachine):
    """One connection's fuzzing, its expectations from a model of the session's episode.

    Class attributes set by `configure` before a run: the server's uri and message limit; the
    shared counters `stats` (what was sent) and `problems` (checks that failed: the run fails)."""

    uri = ""
    limit = 1 << 20
    stats: ClassVar[Counter] = Counter()
    problems: ClassVar[list[str]] = []

    def __init__(self) -> None:
        super().__init__()
        self.ws = None
        self._connect()
        self.stats["hypothesis connections"] += 1

    # -- helpers

    def _connect(self) -> None:
        for attempt in range(50):
            try:
                self.ws = ws_connect(self.uri)
                meta = unpack(self.ws.recv(timeout=REPLY_TIMEOUT_S))
            except (OSError, TimeoutError, ConnectionClosed):
                time.sleep(0.1 * (attempt + 1))
                continue
            if meta.get("type") == "metadata":
                break
            self.problems.append(f"fuzzer refused a session: {meta.get('error')}")
            self.ws.close()
            time.sleep(0.2)
        else:
            raise AssertionError(f"{self.uri}: no session after 50 tries")
        self.tick, self.last_t, self.shape = 0, None, None

    def teardown(self) -> None:
        if self.ws is not None:
            self.ws.close()

    def _ask(self, data: bytes | str) -> dict[str, Any]:
        self.ws.send(data)
        reply = unpack(self.ws.recv(timeout=REPLY_TIMEOUT_S))
        assert isinstance(reply, dict) and reply.get("type") in ("value", "error", "reset"), reply
        return reply

    def _expect_error(self, kind: str, data: bytes | str, *words: str) -> None:
        """A bad message: an error reply naming the problem (one of `words`, if given); the
        session's episode is left as it was."""
        self.stats[kind] += 1
        reply = self._ask(data)
        if reply["type"] == "reset" and _is_reset(data):  # random bytes saying {reset: true}
            self.tick, self.last_t, self.shape = 0, None, None
            return
        error = reply.get("error")
        if reply["type"] != "error" or not isinstance(error, str) or not error:
            self.problems.append(f"{kind}: expected an error, got {reply}")
        elif error.startswith("internal error"):
            self.problems.append(f"{kind}: not named, an internal error: {error!r}")
        elif words and not any(w in error for w in words):
            self.problems.append(f"{kind}: the error {error!r} names none of {words}")

    def _tick(self, t: Any = None, images: Any = None, state: Any = None, **extra) -> dict:
        m = {
            "images": {CAMERA: np.zeros((*(self.shape or IMAGE), 3), np.uint8)}
            if images is None
            else images,
            "state": np.zeros(STATE_DIM, np.float32) if state is None else state,
            "timestamp": (0.0 if self.last_t is None else self.last_t + 0.5) if t is None else t,
            **extra,
        }
        return m

    # -- well-formed requests

    @rule(
        dt=st.floats(0.01, 5.0),
        reset=st.booleans(),
        h=st.integers(MIN_SIDE, 96),
        w=st.integers(MIN_SIDE, 96),
    )
    def good_tick(self, dt, reset, h, w):
        self.stats["good tick"] += 1
        fresh = reset or self.tick == 0
        shape = (h, w) if fresh else self.shape
        t = dt if fresh else self.last_t + dt
        m = self._tick(t, images={CAMERA: np.full((*shape, 3), 7, np.uint8)})
        if reset:
            m["reset"] = True
        reply = self._ask(pack(m))
        want = 0 if fresh else self.tick
        if reply["type"] != "value" or reply.get("tick") != want:
            self.problems.append(f"good tick (tick {want}): got {reply}")
            return
        if not all(0.0 <= reply[k] <= 1.0 for k in ("v_mc", "v_bin", "p_fail")):
            self.problems.append(f"good tick: values out of [0, 1]: {reply}")
        self.tick, self.last_t, self.shape = want + 1, t, shape

    @rule()
    def reset_alone(self):
        self.stats["reset"] += 1
        reply = self._ask(pack({"reset": True}))
        if reply["type"] != "reset":
            self.problems.append(f"reset: got {reply}")
        self.tick, self.last_t, self.shape = 0, None, None

    # -- malformed requests, each answered with a named error

    @rule(data=st.binary(max_size=512))
    def garbage_bytes(self, data):
        self._expect_error("garbage bytes", data)

    @rule(obj=MSGPACK)
    def random_msgpack(self, obj):
        self._expect_error("random msgpack object", msgpack.packb(obj, use_bin_type=True))

    @rule(obj=st.dictionaries(KEYS, MSGPACK, max_size=5))
    def random_request_map(self, obj):
        self._expect_error("random request map", msgpack.packb(obj, use_bin_type=True))

    @rule(kind=st.sampled_from(ARRAY_FAULTS))
    def lying_array(self, kind):
        n = IMAGE[0] * IMAGE[1] * 3
        header = {"__ndarray__": True, "data": bytes(n), "dtype": "|u1", "shape": [*IMAGE, 3]}
        header = {
            "too few bytes": {**header, "data": bytes(n - 1)},
            "object dtype": {**header, "dtype": "|O"},
            "negative shape": {**header, "shape": [-IMAGE[0], -IMAGE[1], 3]},
            "not bytes": {**header, "data": "text"},
        }[kind]
        m = {"images": {CAMERA: header}, "state": [0.0] * STATE_DIM, "timestamp": 99.0}
        self._expect_error(f"array header: {kind}", msgpack.packb(m), "malformed message")

    @rule(kind=st.sampled_from(IMAGE_FAULTS))
    def bad_image(self, kind):
        h, w = self.shape or IMAGE
        image = {
            "float32": np.zeros((h, w, 3), np.float32),
            "2-D": np.zeros((h, w), np.uint8),
            "4 channels": np.zeros((h, w, 4), np.uint8),
            "too small": np.zeros((MIN_SIDE - 1, w, 3), np.uint8),
            "too large": np.zeros((MAX_SIDE + 1, MIN_SIDE, 3), np.uint8),
            "list": [[0, 0, 0]],
            "text": "jpeg",
        }[kind]
        m = self._tick(images={CAMERA: image})
        self._expect_error(f"image: {kind}", pack(m), f"camera {CAMERA}")

    @rule()
    def image_changes_size_mid_episode(self):
        if self.shape is None:
            return
        h, w = self.shape
        m = self._tick(images={CAMERA: np.zeros((h + 1, w, 3), np.uint8)})
        self._expect_error("image: other size mid-episode", pack(m), "earlier ticks were")

    @rule(other=st.text(min_size=1, max_size=10))
    def missing_camera(self, other):
        m = self._tick(images={other: np.zeros((*IMAGE, 3), np.uint8)} if other != CAMERA else {})
        self._expect_error("missing camera", pack(m), "missing camera")

    @rule(kind=st.sampled_from(STATE_FAULTS))
    def bad_state(self, kind):
        state = {
            "NaN": np.array([0, np.nan, 0, 0], np.float32),
            "inf": np.array([np.inf] * STATE_DIM, np.float64),
            "short": np.zeros(STATE_DIM - 1, np.float32),
            "long": np.zeros(STATE_DIM + 1, np.float32),
            "2-D": np.zeros((1, STATE_DIM), np.float32),
            "text": "joints",
            "strings": ["a"] * STATE_DIM,
            "complex": [[1, 2]] * STATE_DIM,
        }[kind]
        self._expect_error(f"state: {kind}", pack(self._tick(state=state)), "state")

    @rule(kind=st.sampled_from(TIMESTAMP_FAULTS))
    def bad_timestamp(self, kind):
        if kind in ("duplicate", "backwards") and self.last_t is None:
            kind = "negative"
        t = {
            "duplicate": self.last_t,
            "backwards": None if self.last_t is None else self.last_t - 0.25,
            "negative": -1.0,
            "NaN": float("nan"),
            "inf": float("inf"),
            "text": "now",
            "bool": True,
        }[kind]
        self._expect_error(f"timestamp: {kind}", pack(self._tick(t=t)), "timestamp")

    @rule(value=st.one_of(st.just(0.0), st.just(-3.0), st.just(float("nan")), st.text()))
    def bad_duration(self, value):
        m = self._tick(t=1.0, reset=True, episode_duration_s=value)
        self._expect_error("episode_duration_s", pack(m), "episode_duration_s")

    @rule(value=st.one_of(INT64, st.text(), st.none()))
    def bad_reset_flag(self, value):
        self._expect_error("reset flag", pack(self._tick(reset=value)), "reset")

    @rule()
    def empty_message(self):
        self._expect_error("empty message", b"", "malformed message")

    @rule()
    def text_frame(self):
        self._expect_error("text frame", json.dumps({"reset": True}), "text message")

    @rule(extra=st.integers(1, 4096))
    def oversized(self, extra):
        self._expect_error("oversized", bytes(self.limit + extra), "over the server's limit")

    # -- faults of the connection itself

    @rule()
    def huge_message(self):
        """Above 4x the limit the websocket layer closes the connection (1009): reconnect."""
        self.stats["huge message (closed)"] += 1
        try:
            self.ws.send(bytes(4 * self.limit + 1))
            reply = unpack(self.ws.recv(timeout=REPLY_TIMEOUT_S))
            self.problems.append(f"huge message: answered {reply}, expected a close")
        except ConnectionClosed as e:
            if e.rcvd is None or e.rcvd.code != 1009:
                self.problems.append(f"huge message: closed with {e.rcvd}, expected 1009")
        self.ws.close()
        self._connect()

    @rule(cut=st.integers(0, 200))
    def abrupt_disconnect(self, cut):
        """Half a frame, then the TCP connection dropped without a close handshake."""
        self.stats["abrupt disconnect mid-frame"] += 1
        _drop_mid_frame(self.ws, cut)
        self._connect()

    def every_case_once(self) -> None:
        """Each named case in turn, before hypothesis draws its own sequences: the sweep that
        makes sure every kind of fault was sent at least once, whatever the draws."""
        self.good_tick(0.5, False, *IMAGE)
        self.good_tick(0.5, False, *IMAGE)
        for kind in TIMESTAMP_FAULTS:
            self.bad_timestamp(kind)
        for kind in STATE_FAULTS:
            self.bad_state(kind)
        for kind in IMAGE_FAULTS:
            self.bad_image(kind)
        for kind in ARRAY_FAULTS:
            self.lying_array(kind)
        self.image_changes_size_mid_episode()
        self.missing_camera("observation.images.other")
        self.garbage_bytes(b"\xc1\x00garbage")  # 0xc1: never used in msgpack
        self._expect_error("nesting bomb", b"\x91" * 100_000, "malformed message")
        self._expect_error("length bomb", b"\xdd\xff\xff\xff\xff", "malformed message")
        self.random_msgpack([1, "two", None])
        self.random_request_map({"images": "none", "state": 3})
        self.bad_duration(0.0)
        self.bad_reset_flag(1)
        self.empty_message()
        self.text_frame()
        self.oversized(1)
        self.huge_message()
        self.good_tick(0.5, True, *IMAGE)
        self.abrupt_disconnect(10)
        self.reset_alone()

    @invariant()
    def server_answers_health(self):
        if not health(self.uri):
            self.problems.append("the health check did not answer")


def _is_reset(data: bytes | str) -> bool:
    """Whether a message is a reset alone, which the server answers with "reset"."""
    try:
        m = unpack(data) if isinstance(data, bytes) else None
    except Exception:
        return False
    return isinstance(m, dict) and m.get("reset") is True and not {"images", "state"} & set(m)


def ws_connect(uri: str, **kwargs):
    """A raw websocket to the server (no proxy, no compression, no size limit on replies)."""
    kwargs = {"max_size": None, "open_timeout": REPLY_TIMEOUT_S, **kwargs}
    return connect(uri, proxy=None, compression=None, **kwargs).__enter__()


def _drop_mid_frame(ws, cut: int) -> None:
    """Send the start of a masked binary frame announcing 1000 bytes, then drop the socket."""
    frame = bytes([0x82, 0x80 | 126]) + struct.pack("!H", 1000) + os.urandom(4)
    try:
        ws.socket.sendall(frame + bytes(cut))
        ws.socket.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    ws.socket.close()
    with contextlib.suppress(Exception):
        ws.close()


def _fuzz_main(queue, uri: str, limit: int, until, seed: int, i: int) -> None:
    """One fuzzing process: rounds of 5 connections (seeds seed, seed + 1, ...) until the
    shared value `until` (time.time()), or the first failed check."""
    configure(uri, limit)
    try:
        sweep = FuzzConnection()
        sweep.every_case_once()
        sweep.teardown()
        FuzzConnection.stats["hypothesis connections"] -= 1  # the sweep's is not hypothesis's
        for r in range(1_000_000):
            if time.time() >= until.value:
                break
            fuzz(5, 30, seed + r)
    except BaseException:
        FuzzConnection.problems.append(f"fuzzer {i}: " + traceback.format_exc(limit=4))
    queue.put({"stats": dict(FuzzConnection.stats), "problems": FuzzConnection.problems})


def _result(queue, process, until: float) -> dict[str, Any]:
    try:
        return queue.get(timeout=max(1.0, until - time.time()))
    except Exception:
        process.kill()
        return {"error": f"{process.name} gave no result"}
    finally:
        process.join(10)


def configure(uri: str, limit: int) -> None:
    FuzzConnection.uri, FuzzConnection.limit = uri, limit
    FuzzConnection.stats, FuzzConnection.problems = Counter(), []


def fuzz(examples: int, steps: int, seed: int) -> None:
    """Hypothesis's run of the state machine, seeded: `examples` connections of up to `steps`
    steps each. A failed check is recorded in `FuzzConnection.problems` and the run goes on; an
    exception (a connection that broke, a reply that never came) ends the run with the steps
    that led to it, unshrunk (shrinking would replay sequences against the live server)."""
    test = get_state_machine_test(
        FuzzConnection,
        settings=settings(
            max_examples=examples,
            stateful_step_count=steps,
            deadline=None,
            database=None,
            suppress_health_check=list(HealthCheck),
            phases=[Phase.explicit, Phase.generate],
        ),
    )
    hypothesis.seed(seed)(test)()


# ---------------------------------------------------------------------- the storm


def storm(uri: str, hz: float, until: float, stats: Counter, problems: list[str]) -> None:
    """Connections opened and dropped at `hz` until time.time() >= until: a third dropped
    mid-frame, a third without a close handshake after one tick, a third that never send."""
    rng = np.random.default_rng(1)
    k = 0
    while time.time() < until:
        time.sleep(1.0 / hz)
        k += 1
        try:
            ws = ws_connect(uri)
            first = unpack(ws.recv(timeout=REPLY_TIMEOUT_S))
        except Exception as e:
            problems.append(f"storm connection {k}: {type(e).__name__}: {e}")
            continue
        if first.get("type") != "metadata":
            problems.append(f"storm connection {k} refused: {first.get('error')}")
            ws.close()
            continue
        kind = k % 3
        if kind == 0:
            stats["storm: dropped mid-frame"] += 1
            _drop_mid_frame(ws, int(rng.integers(0, 100)))
        elif kind == 1:
            stats["storm: one tick, then dropped"] += 1
            m = {"images": {CAMERA: np.zeros((*IMAGE, 3), np.uint8)}, "timestamp": 0.0}
            ws.send(pack({**m, "state": np.zeros(STATE_DIM, np.float32)}))
            ws.socket.close()
            with contextlib.suppress(Exception):
                ws.close()
        else:
            stats["storm: never sent, dropped"] += 1
            ws.socket.close()
            with contextlib.suppress(Exception):
                ws.close()


def slow_reader(uri: str, until: float, stats: Counter) -> None:
    """A client that sends ticks at 2 Hz (a policy's rate) and never reads a reply: its client
    stops reading the socket once one reply waits (max_queue=1), so its replies wait in the
    kernel's socket buffers, and it answers no keepalive ping; the server drops it (its ping
    timeout, about 40 s), and it connects again. The server's memory must not grow with it."""
    m = {"images": {CAMERA: np.zeros((*IMAGE, 3), np.uint8)}, "state": np.zeros(STATE_DIM)}
    while time.time() < until:
        ws = ws_connect(uri, max_queue=1, ping_interval=None)
        j = 0
        try:
            while time.time() < until:
                ws.send(pack({**m, "timestamp": 0.5 * j}))
                j += 1
                stats["slow reader: sent, never read"] += 1
                time.sleep(0.5)
        except (TimeoutError, OSError, ConnectionClosed):
            stats["slow reader: dropped by the server"] += 1
        ws.socket.close()
        with contextlib.suppress(Exception):
            ws.close()


# ---------------------------------------------------------------------- the whole run


def stress(
    uri: str,
    server_pid: int,
    *,
    sessions: int = 2,
    rate_hz: float = 2.0,
    duration_s: float = 20.0,
    episode_ticks: int = 40,
    fuzzers: int = 2,
    storm_hz: float = 5.0,
    slow_readers: int = 1,
    limit: int = 1 << 20,
    seed: int = 0,
) -> dict[str, Any]:
    """Everything at once against a running server; the report (problems: what failed).

    The clock starts once the load process has connected its K sessions (a slow machine's
    process start-up is not counted against the first ticks); the fuzzers start at once and
    stop at the end of the load's window. Whatever goes wrong, no process of the run outlives
    it."""
    ctx = mp.get_context("spawn")
    queue, ready, go = ctx.Queue(), ctx.Event(), ctx.Event()
    start_v = ctx.Value("d", 0.0)
    until_v = ctx.Value("d", math.inf)  # the end, set once the load is ready
    load = ctx.Process(
        target=_load_main,
        args=(queue, ready, go, start_v, uri, sessions, rate_hz, duration_s, episode_ticks),
        daemon=True,
    )
    configure(uri, limit)
    stats, problems = FuzzConnection.stats, FuzzConnection.problems
    # Hypothesis runs one test at a time per process: each fuzzer is its own process, with its
    # own queue for its result.
    fuzz_queues = [ctx.Queue() for _ in range(fuzzers)]
    fuzzing = [
        ctx.Process(
            target=_fuzz_main,
            args=(fuzz_queues[i], uri, limit, until_v, seed + 1000 * i, i),
            daemon=True,
        )
        for i in range(fuzzers)
    ]
    rss: list[tuple[float, float]] = []
    health_ms: list[float] = []
    done = threading.Event()
    start_at = time.time()

    def sample():  # every second: the server's memory, and how fast its health check answers
        while not done.is_set():
            rss.append((time.time() - start_at, rss_mb(server_pid)))
            t0 = time.perf_counter()
            if not health(uri, timeout_s=10):
                problems.append(
                    f"the health check did not answer at {time.time() - start_at:.0f} s"
                )
            health_ms.append(1e3 * (time.perf_counter() - t0))
            done.wait(1.0)

    try:
        for proc in (load, *fuzzing):
            proc.start()
        if not ready.wait(300):
            problems.append("the load process did not connect its sessions within 300 s")
        start_at = time.time() + 0.5
        until = start_at + duration_s
        start_v.value, until_v.value = start_at, until
        go.set()
        workers = [threading.Thread(target=sample, daemon=True)]
        if storm_hz > 0:
            storming = (uri, storm_hz, until, stats, problems)
            workers.append(threading.Thread(target=storm, args=storming, daemon=True))
        if slow_readers:
            reading = (uri, until, stats)
            workers.append(threading.Thread(target=slow_reader, args=reading, daemon=True))
        for w in workers:
            w.start()
        result = _result(queue, load, until + 120)
        for f, q in zip(fuzzing, fuzz_queues, strict=True):
            r = _result(q, f, until + 300)
            problems += r.get("problems", []) + ([r["error"]] if "error" in r else [])
            stats.update(r.get("stats", {}))
        for w in workers[1:]:
            w.join(REPLY_TIMEOUT_S + 60)
        # Every client has closed: the server holds no session (dropped ones are noticed by
        # TCP, within seconds).
        left = sessions_open(uri)
        deadline = time.time() + 30
        while left and time.time() < deadline:
            time.sleep(0.5)
            left = sessions_open(uri)
    finally:
        done.set()
        for proc in (load, *fuzzing):
            if proc.is_alive():
                proc.kill()
            if proc.pid is not None:
                proc.join(10)
    if "error" in result:
        problems.append("load: " + result["error"])
        result = {"served": 0, "late": 0, "refused": 0, "problems": [], "rtt_ms": [], "tick_ms": []}
    problems += result["problems"]
    expected = sessions * int(duration_s * rate_hz)
    if sum(result[k] for k in ("served", "late", "refused")) != expected:
        problems.append(f"{expected} ticks, but counted {result}")
    if left:
        problems.append(f"{left} session(s) still open after every client closed")
    rtt = np.array(result["rtt_ms"] or [math.nan])
    tick = np.array(result["tick_ms"] or [math.nan])
    checks = np.array(health_ms or [math.nan])
    return {
        "sessions": sessions,
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "deadline_ms": 1e3 / rate_hz,
        "ticks": {k: result[k] for k in ("served", "late", "refused")},
        "round_trip_ms": {
            "p50": float(np.percentile(rtt, 50)),
            "p99": float(np.percentile(rtt, 99)),
            "max": float(rtt.max()),
        },
        # The server's own time per tick (unpack to the head's answer), without its queue.
        "server_tick_ms": {
            "p50": float(np.percentile(tick, 50)),
            "p99": float(np.percentile(tick, 99)),
            "max": float(tick.max()),
        },
        "attack": {"fuzzers": fuzzers, "storm_hz": storm_hz, "slow_readers": slow_readers},
        "fuzz": dict(sorted(stats.items())),
        "fuzz_messages": int(sum(n for k, n in stats.items() if k != "hypothesis connections")),
        "memory": memory_report(rss),
        "health_check_ms": {"p50": float(np.median(checks)), "max": float(checks.max())},
        "sessions_left": left,
        "server_alive": bool(health(uri)),
        "problems": problems,
    }


def memory_report(rss: list[tuple[float, float]]) -> dict[str, Any]:
    """RSS at the start and end of the run and the growth rate over its second half."""
    t = np.array([x for x, _ in rss if x >= 0])
    m = np.array([y for x, y in rss if x >= 0])
    if len(t) < 4:
        return {"start_mb": float("nan"), "end_mb": float("nan"), "max_mb": float("nan"),
                "slope_mb_per_min_2nd_half": float("nan")}  # fmt: skip
    half = t >= t[-1] / 2
    slope = np.polyfit(t[half], m[half], 1)[0] * 60 if half.sum() >= 2 else float("nan")
    step = max(1, len(t) // 120)  # at most about 120 samples kept in the report
    pairs = list(zip(t, m, strict=True))
    return {
        "rss_mb": [[round(float(x), 1), round(float(y), 1)] for x, y in pairs[::step]],
        "start_mb": float(m[0]),
        "end_mb": float(m[-1]),
        "max_mb": float(m.max()),
        "slope_mb_per_min_2nd_half": float(slope),
    }


def print_report(r: dict[str, Any]) -> None:
    t = r["ticks"]
    total = sum(t.values())
    print(
        f"{r['sessions']} session(s) at {r['rate_hz']:g} Hz for {r['duration_s']:g} s "
        f"(deadline {r['deadline_ms']:.0f} ms): {total} ticks, served {t['served']}, "
        f"late {t['late']}, refused {t['refused']}; round trip p50 "
        f"{r['round_trip_ms']['p50']:.1f} ms, p99 {r['round_trip_ms']['p99']:.1f} ms, "
        f"max {r['round_trip_ms']['max']:.1f} ms; the server's own tick p50 "
        f"{r['server_tick_ms']['p50']:.1f} ms, p99 {r['server_tick_ms']['p99']:.1f} ms"
    )
    a = r["attack"]
    print(
        f"beside them: {a['fuzzers']} fuzzer(s), a storm at {a['storm_hz']:g} connections/s, "
        f"{a['slow_readers']} slow reader(s)"
    )
    print(f"fuzz and storm: {r['fuzz_messages']} requests and connections")
    for kind, n in r["fuzz"].items():
        print(f"  {kind:44s} {n:7d}")
    m = r["memory"]
    print(
        f"server RSS: {m['start_mb']:.0f} MiB at the start, {m['end_mb']:.0f} at the end, "
        f"max {m['max_mb']:.0f}; growth over the second half "
        f"{m['slope_mb_per_min_2nd_half']:+.2f} MiB/min"
    )
    h = r["health_check_ms"]
    print(f"health check: p50 {h['p50']:.1f} ms, max {h['max']:.1f} ms")
    print(f"sessions left open: {r['sessions_left']}; server alive: {r['server_alive']}")
    for p in r["problems"]:
        print(f"PROBLEM: {p}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--export", type=Path, help="an export (default: a random one, tiny shapes)")
    p.add_argument("--sessions", default="2", help="K, or a list: 1,4,16 (one run each)")
    p.add_argument("--rate-hz", type=float, default=2.0)
    p.add_argument("--duration-s", type=float, default=60.0)
    p.add_argument("--episode-ticks", type=int, default=40)
    p.add_argument("--fuzzers", type=int, default=2)
    p.add_argument("--storm-hz", type=float, default=5.0, help="0: no storm")
    p.add_argument("--slow-readers", type=int, default=1, choices=(0, 1))
    p.add_argument("--max-message-mb", type=float, default=0.25)
    p.add_argument("--seed", type=int, default=0, help="the fuzzers' hypothesis seeds start here")
    p.add_argument(
        "--server-threads", type=int, default=1, help="the server's torch threads (0: default)"
    )
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="stress_serve_"))
    export = args.export or write_random_export(tmp / "export")
    limit = int(args.max_message_mb * (1 << 20))
    reports = []
    for k in (int(x) for x in args.sessions.split(",")):
        cap = str(k + args.fuzzers + 8)
        log = tmp / f"serve_{k}.log"
        with serve_process(
            export, "--max-message-mb", str(args.max_message_mb), "--max-sessions", cap,
            log=log, threads=args.server_threads,
        ) as (uri, proc):  # fmt: skip
            r = stress(
                uri, proc.pid, sessions=k, rate_hz=args.rate_hz, duration_s=args.duration_s,
                episode_ticks=args.episode_ticks, fuzzers=args.fuzzers, storm_hz=args.storm_hz,
                slow_readers=args.slow_readers,
                limit=limit, seed=args.seed,
            )  # fmt: skip
        r["server_threads"] = args.server_threads
        print(f"server: {args.server_threads or 'default'} torch thread(s); log {log}")
        print_report(r)
        reports.append(r)
    if args.json:
        args.json.write_text(json.dumps(reports, indent=1))
    return 1 if any(r["problems"] for r in reports) else 0


if __name__ == "__main__":
    sys.exit(main())
