"""Shared test fixtures: where `../shared/` lives, and the real console script.

The whole run (and every process it starts: `vf` commands, the sharded sweep) has
`jax_numpy_rank_promotion="raise"`, so an implicit broadcast of arrays of different ranks in
the JAX code is an error rather than a silent shape bug; the variable is read when jax is
imported, so it is set before any test module imports it.

The whole run also shares JAX's persistent compilation cache (`jax_cache_dir`): the same
training programs are compiled by many tests and by the `vf` processes they start, and each
one after the first loads the executable instead of compiling it. At the end the run prints the
XLA compile time of the pytest process and the number of processes it started (`pytest
--durations` lists the slowest tests beside them).
"""

import contextlib
import hashlib
import importlib.abc
import importlib.metadata
import importlib.util
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import pytest

os.environ["JAX_NUMPY_RANK_PROMOTION"] = "raise"
# `model.matmul=auto` trains in bf16 on CPUs with fast bf16 matmuls and in float32 elsewhere: the
# suite's tolerances (golden numbers, vmapped against single runs, two hosts against one) are
# float32's, so auto is pinned to float32 here, whatever CPU runs the tests (a caller may set
# VFJAX_MATMUL=bfloat16 to run them in bf16). tests/test_precision.py moves it.
os.environ.setdefault("VFJAX_MATMUL", "float32")


def jax_cache_dir() -> Path:
    """Where the run keeps JAX's persistent compilation cache: outside the clone (a fresh clone
    on a warm machine finds it), in a folder per CPU kind and jax/jaxlib version. XLA compiles
    for the instruction set of the CPU it runs on, and JAX's cache key names the platform
    ("cpu"), the devices and the versions: an executable built on a machine with AVX-512 must
    never be offered to one without, so the folder's name is a hash of the CPU's feature flags
    (and of the versions)."""
    flags = ""
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith("flags")), "")
    if not flags:  # not Linux: the machine's own description
        import platform

        flags = f"{platform.machine()} {platform.processor()} {platform.node()}"
    versions = []
    for dist in ("jax", "jaxlib"):
        try:
            versions.append(f"{dist}=={importlib.metadata.version(dist)}")
        except importlib.metadata.PackageNotFoundError:
            versions.append(f"{dist} missing")
    key = hashlib.sha256("\n".join([" ".join(sorted(flags.split())), *versions]).encode())
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return cache / "vfjax" / "jax-cache" / key.hexdigest()[:16]


# JAX's persistent compilation cache for this process and every process it starts (they inherit
# the environment); a caller's own setting wins (JAX_COMPILATION_CACHE_DIR= to a fresh folder
# for a cold run). Every program is cached, however quick to compile or small (JAX's defaults
# keep only those that took a second or more).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(jax_cache_dir()))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")
# A size limit turns on JAX's eviction, and with it the cache's file lock around every read and
# write: the two test workers and their `vf` processes write the same entries at the same time,
# and without the lock one could read another's half-written file (JAX then warns and compiles).
os.environ.setdefault("JAX_COMPILATION_CACHE_MAX_SIZE", str(4 << 30))
if "jax" in sys.modules:  # imported already (by a plugin): the variables came too late
    _jax = sys.modules["jax"]
    _jax.config.update("jax_numpy_rank_promotion", "raise")
    if os.environ["JAX_COMPILATION_CACHE_DIR"]:
        _jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    _jax.config.update(
        "jax_persistent_cache_min_compile_time_secs",
        float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
    )
    _jax.config.update(
        "jax_persistent_cache_min_entry_size_bytes",
        int(os.environ["JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES"]),
    )
    _jax.config.update(
        "jax_compilation_cache_max_size", int(os.environ["JAX_COMPILATION_CACHE_MAX_SIZE"])
    )


def mend_jax_cache(folder: Path) -> int:
    """Delete every entry of JAX's cache that has no access-time file; returns how many.

    JAX writes an entry (`KEY-cache`, not atomically) and then its `KEY-atime`; with a size
    limit it reads every entry's `KEY-atime` before each write. An entry whose process was
    killed between the two (the kill tests do that) is perhaps cut off, and makes every later
    write fail, so that nothing new is cached again: it once went five hours that way, every run
    compiling afresh. Run by the controlling pytest process before its workers start."""
    mended = 0
    with contextlib.suppress(OSError):
        for entry in folder.glob("*-cache"):
            if not entry.with_name(entry.name.removesuffix("-cache") + "-atime").exists():
                with contextlib.suppress(OSError):
                    entry.unlink()
                    mended += 1
    return mended


if os.environ["JAX_COMPILATION_CACHE_DIR"] and "PYTEST_XDIST_WORKER" not in os.environ:
    mend_jax_cache(Path(os.environ["JAX_COMPILATION_CACHE_DIR"]))

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("VFJAX_SHARED", ROOT.parent / "shared"))


# ------------------------------------------------------------- what the run spent, at its end
# XLA's compile time as JAX reports it (`/jax/core/compile/backend_compile_duration`: one event
# per program handed to XLA, a load from the persistent cache included) and the cache's hits, in
# this process only: a `vf` subprocess compiles in its own process, where no listener is. The
# processes started: every subprocess.Popen (subprocess.run and check_output, asyncio's
# subprocesses) and every os.fork (multiprocessing's default start on Linux) of this process.
COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"
SPENT = {"compile_s": 0.0, "compiles": 0, "cache_hits": 0, "popen": 0, "forks": 0, "jax": False}


def _on_duration(event: str, duration_s: float, **_) -> None:
    if event == COMPILE_EVENT:
        SPENT["compile_s"] += duration_s
        SPENT["compiles"] += 1


def _on_event(event: str, **_) -> None:
    if event == CACHE_HIT_EVENT:
        SPENT["cache_hits"] += 1


def _listen_to(jax_module) -> None:
    if SPENT["jax"]:
        return
    SPENT["jax"] = True
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_on_duration)
    jax.monitoring.register_event_listener(_on_event)


class _WhenJaxImports(importlib.abc.MetaPathFinder):
    """Registers the listeners as soon as something imports jax (importing it here would cost
    every test run seconds, those that never touch jax included)."""

    def find_spec(self, fullname, path, target=None):
        if fullname != "jax":
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec("jax")
        if spec is None or spec.loader is None:
            return spec
        exec_module = spec.loader.exec_module

        def exec_then_listen(module):
            exec_module(module)
            _listen_to(module)

        spec.loader.exec_module = exec_then_listen
        return spec


if "jax" in sys.modules:
    _listen_to(sys.modules["jax"])
else:
    sys.meta_path.insert(0, _WhenJaxImports())

_popen_init = subprocess.Popen.__init__
_in_popen = threading.local()  # a Popen with a preexec_fn forks through os.fork's hooks too


def _counted_popen_init(self, *args, **kwargs):
    SPENT["popen"] += 1
    _in_popen.now = True
    try:
        _popen_init(self, *args, **kwargs)
    finally:
        _in_popen.now = False


def _counted_fork() -> None:
    if not getattr(_in_popen, "now", False):
        SPENT["forks"] += 1


subprocess.Popen.__init__ = _counted_popen_init
os.register_at_fork(after_in_parent=_counted_fork)


# Under pytest-xdist (`make test`: two workers) each worker counts in its own process and hands
# its figures to the controller when it finishes; the controller prints their sum.
WORKERS: list[dict] = []


def pytest_sessionfinish(session):
    workeroutput = getattr(session.config, "workeroutput", None)
    if workeroutput is not None:  # an xdist worker
        workeroutput["vfjax_spent"] = dict(SPENT)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    spent = getattr(node, "workeroutput", {}).get("vfjax_spent")
    if spent is not None:
        WORKERS.append(spent)


# Each module's time (setup, call and teardown of its tests, summed), from the reports the
# controller receives (its own, or its workers'): what LONGEST_FIRST below is ordered by.
MODULE_S: dict[str, float] = {}


def pytest_runtest_logreport(report):
    module = report.nodeid.split("::")[0]
    MODULE_S[module] = MODULE_S.get(module, 0.0) + report.duration


def pytest_terminal_summary(terminalreporter):
    if getattr(terminalreporter.config, "workeroutput", None) is not None:
        return  # a worker: the controller reports
    if MODULE_S:
        slowest = sorted(MODULE_S.items(), key=lambda kv: -kv[1])[:15]
        terminalreporter.write_line(
            "slowest modules: " + ", ".join(f"{Path(m).name} {t:.0f} s" for m, t in slowest)
        )
    where, parts = "the pytest process", [SPENT]
    if WORKERS:
        where, parts = f"the {len(WORKERS)} pytest worker processes", WORKERS
    s = {k: sum(p[k] for p in parts) for k in ("compile_s", "compiles", "cache_hits")}
    s |= {k: sum(p[k] for p in parts) for k in ("popen", "forks")}
    if any(p["jax"] for p in parts):
        cache = os.environ.get("JAX_COMPILATION_CACHE_DIR") or "off"
        terminalreporter.write_line(
            f"XLA compile time in {where}: {s['compile_s']:.1f} s over "
            f"{s['compiles']} programs, {s['cache_hits']} of them loaded from the persistent "
            f"cache ({cache}); not counted: compiles inside the processes they started"
        )
    else:
        terminalreporter.write_line(f"XLA compile time in {where}: jax never imported")
    terminalreporter.write_line(
        f"processes started by {where}: {s['popen'] + s['forks']} "
        f"({s['popen']} subprocess.Popen, {s['forks']} os.fork)"
    )


# The modules that take longest, in the order of their time in a full run (the summary's
# "slowest modules" line and --durations), collected first: pytest-xdist's `--dist loadfile` hands whole modules to the
# workers in collection order, so the long ones start at once and the many short ones fill in
# around them, and the two workers finish together. A module not named keeps its place after
# these; the order changes when a test runs, never what it checks.
LONGEST_FIRST = (
    "test_demo.py",
    "test_sweep.py",
    "test_extract_ray.py",
    "test_exp_bf16_encoder.py",
    "test_own_robot.py",
    "test_train_cli.py",
    "test_packaging.py",
    "test_compile_cache.py",
    "test_sim_dataset.py",
    "test_disk_full.py",
    "test_lerobot_train.py",
    "test_determinism.py",
    "test_extract_cli.py",
    "test_encoders.py",
    "test_train.py",
    "test_exp_label_ablation.py",
    "test_exp_hil.py",
    "test_exp_binary_only.py",
    "test_serve.py",
    "test_monitor.py",
    "test_sim_scene.py",
    "test_bench_gpu.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: ties keep order


@pytest.fixture(autouse=True)
def _normal_scheduling(request):
    """Keep the test process's main thread under the normal scheduling policy.

    Once a fresh-clone run had its main thread moved to SCHED_FIFO at priority 99 by something
    in or around an earlier test (nothing in this code base sets a policy); every thread it
    started after that inherited it, and in the serving tests two such threads spinning on the
    two cores starved the critic's own thread for half an hour. A test that finds the policy
    changed puts it back and says which test it followed, so that the run neither hangs nor
    hides it. The cause, found since: lerobot's SVT-AV1 encoder run as root makes its threads and
    its caller SCHED_FIFO 99 (tests/test_scheduling.py); vfjax's own encoding paths now run under
    features.scheduling.normal_scheduling, and this stays as a net for the tests that call
    lerobot's writer directly."""
    yield
    with contextlib.suppress(AttributeError, OSError):  # not Linux, or not allowed
        policy = os.sched_getscheduler(0)
        if policy != os.SCHED_OTHER:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            warnings.warn(
                f"the main thread was under scheduling policy {policy} after "
                f"{request.node.nodeid}: put back to SCHED_OTHER",
                stacklevel=1,
            )


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not (SHARED / "datasets").is_dir():
        pytest.skip(f"shared data not found at {SHARED} (set VFJAX_SHARED)")
    return SHARED


@pytest.fixture(scope="session")
def vf_exe() -> str:
    """The installed `vf` console script of this environment."""
    exe = Path(sys.executable).parent / "vf"
    if not exe.exists():
        found = shutil.which("vf")
        if not found:
            pytest.fail("the `vf` console script is not installed (run `make setup`)")
        return found
    return str(exe)


@contextlib.contextmanager
def vf_serve_process(vf_exe: str, export, *args: str, timeout_s: float = 180):
    """`vf serve EXPORT` on a free loopback port as its own process, until it answers its health
    check; yields `(uri, log)`, `log` a list that holds the server's output once it stopped
    (SIGINT, as a user's Ctrl-C; SIGKILL if it does not stop within 30 s). The output goes to a
    temporary file, not a pipe: a pipe nobody reads fills up and stalls a talkative server."""
    import tempfile

    from vfjax.client import health

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [vf_exe, "serve", str(export), "--host", "127.0.0.1", "--port", str(port), *args]
    with tempfile.TemporaryFile(mode="w+") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, text=True)
        uri, log = f"ws://127.0.0.1:{port}", []

        def output() -> str:
            out.flush()
            out.seek(0)
            return out.read()

        try:
            deadline = time.monotonic() + timeout_s
            while not health(uri) and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.2)
            assert health(uri), output() if proc.poll() is not None else "no health"
            yield uri, log
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
            log.append(output())
