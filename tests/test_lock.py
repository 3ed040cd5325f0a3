"""One writer per output: a second command aimed at an output another process is writing is
refused at once, naming that process; a lock left by a killed process never blocks."""

import json
import os
import signal
import subprocess
import sys
import textwrap

import pytest
from typer.testing import CliRunner

from vfjax.cli import WRITES, app
from vfjax.formats.lock import OutputBusy, lock_path, writing

# Holds the lock on argv[1] as `vf COMMAND` would, says so, and waits to be killed.
HOLD = textwrap.dedent(
    """
    import sys, time
    from vfjax.formats.lock import writing
    with writing(sys.argv[1], "vf train --out " + sys.argv[1]):
        print("held", flush=True)
        time.sleep(600)
    """
)


@pytest.fixture
def holder():
    """Start a process that holds the lock on a path; yields (start(path) -> Popen)."""
    procs = []

    def start(path):
        p = subprocess.Popen(
            [sys.executable, "-c", HOLD, str(path)], stdout=subprocess.PIPE, text=True
        )
        procs.append(p)
        assert p.stdout.readline().strip() == "held"
        return p

    yield start
    for p in procs:
        p.kill()
        p.wait()


def test_a_second_writer_is_refused_naming_the_first_and_a_killed_ones_lock_never_blocks(
    tmp_path, holder
):
    out = tmp_path / "runs" / "main"
    first = holder(out)
    with pytest.raises(OutputBusy) as refused:
        with writing(out):
            pytest.fail("entered an output another process holds")
    text = str(refused.value)
    assert f"pid {first.pid} on " in text and f"vf train --out {out}" in text
    assert str(out) in text and "wait for it to finish or stop it" in text
    # The kernel drops the lock with its process, however it ends: the stale file is taken over.
    first.send_signal(signal.SIGKILL)
    first.wait()
    assert lock_path(out).exists()
    with writing(out, "vf train (second)"):
        info = json.loads(lock_path(out).read_text())
        assert info["pid"] == os.getpid() and info["command"] == "vf train (second)"
    # Let go at the end of the block, its file deleted
    assert not lock_path(out).exists()
    fresh = tmp_path / "new" / "run"
    with writing(fresh):
        assert lock_path(fresh).exists() and not fresh.exists()  # the lock never makes the output
    assert not (tmp_path / "new").exists()  # nor leaves the folders it made for its file


def test_other_outputs_are_not_held(tmp_path, holder):
    holder(tmp_path / "a")
    with writing(tmp_path / "b"), writing(tmp_path / "a.parquet"):
        pass
    with writing("gs://bucket/store"):  # a store at a URL: nothing to lock
        pass


# Every command that writes an output, with the arguments it needs to get past its parser; the
# lock comes before anything is read, so the inputs need not exist.
ARGS = {
    "extract": ["extract", "DATASET", "--out", "{out}"],
    "train": ["train", "STORE", "--out", "{out}"],
    "sweep": ["sweep", "STORE", "--sweep", "seeds", "--out", "{out}"],
    "weights": ["weights", "RUN", "--dataset", "DS", "--scheme", "awr", "--out", "{out}"],
    "progress": ["progress", "RUN", "--dataset", "DS", "--out", "{out}"],
    "filter": ["filter", "RUN", "--dataset", "DS", "--out", "{out}"],
    "export": ["export", "RUN", "--out", "{out}"],
    "sim": ["sim", "--task", "transfer-cube", "--out", "{out}"],
}


def test_the_commands_list_is_every_writing_command():
    assert set(ARGS) == set(WRITES)


@pytest.mark.parametrize("command", sorted(ARGS))
def test_every_writing_command_is_refused_on_a_held_output(tmp_path, holder, command):
    out = tmp_path / ("out.parquet" if command in ("weights", "progress") else "out")
    first = holder(out)
    args = [a.format(out=out) for a in ARGS[command]]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    assert "is being written by another process" in result.output
    assert f"pid {first.pid} " in result.output
    assert "Traceback" not in result.output
    assert not out.exists()  # refused before anything was written


def test_a_sweeps_other_processes_hold_nothing(tmp_path, holder):
    from vfjax.cli import _holds

    out = tmp_path / "sweep"
    holder(out)
    ran = []
    sweep = _holds("sweep", lambda **kw: ran.append(kw["process_id"]))
    # Process 1 of a distributed sweep writes into process 0's output: not refused by the lock.
    sweep(out=out, distributed=True, process_id=1)
    assert ran == [1]
    with pytest.raises(OutputBusy):  # process 0 is, as a sweep on one process is
        sweep(out=out, distributed=True, process_id=0)
    with pytest.raises(OutputBusy):
        sweep(out=out, distributed=False, process_id=None)
