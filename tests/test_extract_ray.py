"""`vf extract --ray`: the extraction on a real local Ray cluster (started by the command itself,
`--ray local`), against the store one process writes.

Short form (`slow`): a tiny dataset (tests/tiny_lerobot.py) on one actor, killed (SIGKILL) once
the store has its first episode, while it encodes the next; Ray restarts it and retries that
episode, and the store equals the single-process one (the same command without `--ray`, run in
this process) bit for bit. Long form (`long`): the same kill on the whole shared G1 set with two
actors, one of them killed, against tests/g1.py's `g1_store`; and the driver killed mid-run, its
cluster gone with it, and the same command run again finishing the store.
"""

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import tiny_lerobot as tiny

pytest.importorskip("torch")
pytest.importorskip("ray")
pytestmark = pytest.mark.torch

from g1 import G1, g1_store_fixture  # noqa: E402, F401  (the g1_store fixture)
from toy import FAST, VIEWS_TOML, run  # noqa: E402

from vfjax.formats.store import EPISODE_MARKERS, IncompleteStoreError, open_store  # noqa: E402

RAY = ["--ray", "local", "--ray-workers", "2", "--ray-cpus", "1"]
# The short form's dataset (MPEG-4, 10 fps): a short first episode, whose journal entry is the
# signal to kill, and three more of 16 samples (0.5 s apart, 2 views each): 4 + 3 * 16 rows.
LENGTHS, ROWS = (20, 80, 80, 80), 52


def _markers(store: Path) -> int:
    folder = store / EPISODE_MARKERS
    return len(list(folder.glob("*.json"))) if folder.is_dir() else 0


def _parent(pid: int) -> int:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return 0
    return int(stat.rsplit(")", 1)[1].split()[1])  # the field after the state


def _ray_workers(driver: int) -> list[int]:
    """PIDs of the processes Ray titled as our actor (`ray::_Worker...`) under `driver` (its
    cluster's raylet is the driver's child): another cluster on the machine is not ours."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            if cmd.startswith(b"ray::_Worker"):
                pid = int(d.name)
                while pid > 1 and pid != driver:
                    pid = _parent(pid)
                if pid == driver:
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


def _start(vf_exe: str, args: list[str], out: Path, ray=RAY) -> subprocess.Popen:
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    cmd = [vf_exe, "extract", *args, "--out", str(out), *ray]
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


@pytest.fixture(scope="module")
def tiny_setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("ray-tiny")
    (root / "views.toml").write_text(VIEWS_TOML)
    dataset = tiny.write_v2(root / "ds", lengths=LENGTHS)
    args = [f"{dataset}=rollout", "--views", str(root / "views.toml"), *FAST]
    res = run("extract", *args, "--out", root / "whole")  # one process: this one
    assert res.exit_code == 0, res.output
    assert open_store(root / "whole").n_rows == ROWS
    return args, root / "whole"


@pytest.mark.slow
def test_a_killed_ray_worker_is_retried_and_the_store_is_the_single_process_one(
    tiny_setup, tmp_path, vf_exe
):
    """One actor: when the store has its first episode the actor has the second in hand (the
    pool hands it the next episode as the driver takes a result), so the kill lands on an
    episode in flight, which Ray retries on the restarted actor."""
    args, whole = tiny_setup
    out = tmp_path / "ray"
    proc = _start(vf_exe, args, out, [*RAY[:2], "--ray-workers", "1", *RAY[4:]])
    try:
        _wait_for_markers(proc, out, 1)
        workers = _ray_workers(proc.pid)
        assert len(workers) == 1, workers
        os.kill(workers[0], signal.SIGKILL)
        done = _markers(out)
        text, _ = proc.communicate(timeout=600)
        assert proc.returncode == 0, text
    finally:
        _reap(proc)
    assert done < len(LENGTHS)  # the kill came before the last episode was written
    assert "ray: 1 actor(s) of 1 CPU / 0 GPU" in text
    assert f"{len(LENGTHS)} episodes, {ROWS} rows" in text  # the report covers the whole store
    _same_store(out, whole)  # nothing missing, nothing twice, the same bits


@pytest.mark.slow
@pytest.mark.long
def test_a_killed_ray_worker_of_two_on_the_whole_g1_set(setup, tmp_path, vf_exe):
    """The short form's kill at the full size: two actors, the whole G1 set, one actor killed
    once the store has two episodes."""
    args, whole = setup
    out = tmp_path / "ray"
    proc = _start(vf_exe, args, out)
    try:
        _wait_for_markers(proc, out, 2)
        workers = _ray_workers(proc.pid)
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
