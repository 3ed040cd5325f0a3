"""`vf extract --ray`: the extraction on a real local Ray cluster (started by the command itself,
`--ray local`), against the store one process writes.

Short form (`slow`): two actors, one of them killed (SIGKILL) once the store has its first
episodes; Ray restarts it and retries its episode, and the store equals the single-process one
bit for bit (the single-process store: tests/g1.py's `g1_store`, the same command without
`--ray`). Long form (`long`): the driver killed mid-run, its cluster gone with it, and the
same command run again finishing the store.
"""

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("torch")
pytest.importorskip("ray")
pytestmark = pytest.mark.torch

from g1 import G1, g1_store_fixture  # noqa: E402, F401  (the g1_store fixture)
from toy import FAST, VIEWS_TOML, run  # noqa: E402

from vfjax.formats.store import EPISODE_MARKERS, IncompleteStoreError, open_store  # noqa: E402

RAY = ["--ray", "local", "--ray-workers", "2", "--ray-cpus", "1"]


def _markers(store: Path) -> int:
    folder = store / EPISODE_MARKERS
    return len(list(folder.glob("*.json"))) if folder.is_dir() else 0


def _ray_workers() -> list[int]:
    """PIDs of the processes Ray titled as our actor (`ray::_Worker...`)."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            if cmd.startswith(b"ray::_Worker"):
                pids.append(int(d.name))
    return pids


def _same_store(a: Path, b: Path) -> None:
    x, y = open_store(a), open_store(b)
    strip = lambda meta: {k: v for k, v in meta.items() if k != "created"}  # noqa: E731
    assert json.dumps(strip(x.meta), sort_keys=True) == json.dumps(strip(y.meta), sort_keys=True)
    for name, value in y.load().items():
        np.testing.assert_array_equal(x.read(name), value, err_msg=name)


@pytest.fixture(scope="module")
def setup(shared_dir, tmp_path_factory, g1_store):
    root = tmp_path_factory.mktemp("ray")
    views = root / "views.toml"
    views.write_text(VIEWS_TOML)
    args = [str(shared_dir / G1), "--views", str(views), *FAST]
    return args, g1_store  # the store of the same command in one process


def _start(vf_exe: str, args: list[str], out: Path) -> subprocess.Popen:
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    cmd = [vf_exe, "extract", *args, "--out", str(out), *RAY]
    return subprocess.Popen(
        cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True,  # its Ray processes in its own group, to clean up after
    )  # fmt: skip


def _wait_for_markers(proc, store: Path, n: int, timeout_s: float = 600) -> None:
    deadline = time.monotonic() + timeout_s
    while _markers(store) < n and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the extraction finished (or failed) before the kill:\n" + (
        proc.stdout.read() if proc.stdout else ""
    )


def _reap(proc) -> None:
    """The command and every process of its session (its Ray cluster) gone."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(timeout=30)


@pytest.mark.slow
def test_a_killed_ray_worker_is_retried_and_the_store_is_the_single_process_one(
    setup, tmp_path, vf_exe
):
    args, whole = setup
    out = tmp_path / "ray"
    proc = _start(vf_exe, args, out)
    try:
        _wait_for_markers(proc, out, 2)
        workers = _ray_workers()
        assert len(workers) == 2, workers
        os.kill(workers[0], signal.SIGKILL)
        text, _ = proc.communicate(timeout=600)
        assert proc.returncode == 0, text
    finally:
        _reap(proc)
    assert "ray: 2 actor(s) of 1 CPU / 0 GPU" in text
    assert "12 episodes, 305 rows" in text  # the report covers the whole store
    _same_store(out, whole)  # nothing missing, nothing twice, the same bits


@pytest.mark.slow
@pytest.mark.long
def test_a_killed_ray_driver_leaves_a_store_the_same_command_finishes(setup, tmp_path, vf_exe):
    args, whole = setup
    out = tmp_path / "ray"
    proc = _start(vf_exe, args, out)
    try:
        _wait_for_markers(proc, out, 3)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        _reap(proc)
    done = _markers(out)
    assert 3 <= done < 12
    with pytest.raises(IncompleteStoreError):
        open_store(out)
    again = _start(vf_exe, args, out)
    try:
        text, _ = again.communicate(timeout=600)
        assert again.returncode == 0, text
    finally:
        _reap(again)
    assert f"resumed: {done} episodes were finished by an earlier run" in text
    _same_store(out, whole)


def test_ray_options_are_checked_before_anything_runs(tmp_path):
    res = run("extract", tmp_path / "nope", "--out", tmp_path / "s", "--random-init",
              "--ray", "local", "--ray-workers", "0")  # fmt: skip
    assert res.exit_code == 2 and "--ray-workers must be >= 1, got 0" in res.output
    assert not (tmp_path / "s").exists()
