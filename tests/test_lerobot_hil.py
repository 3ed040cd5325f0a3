"""LeRobot's HIL conventions read as its tools record them, on datasets written by lerobot's own
writer (no cameras, so each takes a second): every takeover flag name LeRobot writes, the
`next.success` flag and a sparse `next.reward` as the episode's outcome (a dense reward says
nothing), and a dataset named by its repo id, read from LeRobot's local cache and never
downloaded."""

import csv
import os
import subprocess
import sys

import numpy as np
import pytest
import tiny_lerobot as tiny
from typer.testing import CliRunner

from vfjax.cli import app
from vfjax.formats import lerobot as LR
from vfjax.formats.annotations import INTERVALS_CSV

LENGTHS = (10, 12, 8)
runner = CliRunner()
pytestmark = pytest.mark.torch


@pytest.fixture(autouse=True)
def _offline(monkeypatch):
    pytest.importorskip("lerobot")
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")


def _write(root, **kw):
    kw.setdefault("with_takeover", False)
    return tiny.write_v30(root, lengths=LENGTHS, cameras=(), **kw)


def _outcomes(root) -> dict:
    return {e: info.outcome for e, info in LR.read_lerobot_episodes(root).items()}


@pytest.mark.parametrize("key", LR.TAKEOVER_KEYS)
def test_each_takeover_flag_name_lerobot_writes(tmp_path, key):
    root = _write(tmp_path / "d", with_takeover=True, takeover_key=key)
    frames = LR.read_frame_table(root)  # the weights' reader
    assert frames["takeover_key"] == key
    expected = [tiny.takeover(e, k) for e, n in enumerate(LENGTHS) for k in range(n)]
    np.testing.assert_array_equal(frames["takeover"], expected)
    ds = LR.open_dataset(root)  # the extraction's reader
    assert ds.takeover_key == key
    cols = LR.FrameTables(ds).read(ds.episodes[1])
    np.testing.assert_array_equal(cols["takeover"], [tiny.takeover(1, k) for k in range(12)])


def test_next_success_is_the_outcome_annotations_start_from(tmp_path):
    # Episode 0 succeeds on its last frame, episode 1 never, episode 2 from frame 5 on.
    done = {0: 9, 2: 5}
    root = _write(
        tmp_path / "d", extra={"next.success": ("bool", lambda e, k: e in done and k >= done[e])}
    )
    assert _outcomes(root) == {0: "success", 1: "failure", 2: "success"}
    ann = tmp_path / "ann"
    res = runner.invoke(app, ["annotations", "init", str(root), "--annotations", str(ann)])
    assert res.exit_code == 0, res.output
    assert "0 of unknown outcome" in res.output
    with (ann / INTERVALS_CSV).open() as f:
        rows = {int(r["episode"]): r["outcome"] for r in csv.DictReader(f)}
    assert rows == {0: "success", 1: "failure", 2: "success"}


def test_a_sparse_reward_is_the_outcome_and_a_dense_one_is_not(tmp_path):
    # HIL-SERL's gym_manipulator: reward 1 on the frame that succeeds, 0 elsewhere.
    sparse = _write(
        tmp_path / "sparse",
        extra={"next.reward": ("float32", lambda e, k: float(e != 1 and k == LENGTHS[e] - 1))},
    )
    assert _outcomes(sparse) == {0: "success", 1: "failure", 2: "success"}
    dense = _write(tmp_path / "dense", extra={"next.reward": ("float32", lambda e, k: k / 20)})
    assert _outcomes(dense) == {0: None, 1: None, 2: None}
    # next.success wins over the reward when a dataset has both.
    both = _write(
        tmp_path / "both",
        extra={
            "next.success": ("bool", lambda e, k: False),
            "next.reward": ("float32", lambda e, k: 1.0),
        },
    )
    assert set(_outcomes(both).values()) == {"failure"}


def test_a_repo_id_is_read_from_lerobots_local_cache(tmp_path, monkeypatch):
    home = tmp_path / "lerobot-home"
    monkeypatch.setenv("HF_LEROBOT_HOME", str(home))
    root = _write(home / "someone" / "tiny_hil", with_takeover=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    assert LR.resolve_dataset("someone/tiny_hil") == root.resolve()
    frames = LR.read_frame_table("someone/tiny_hil")
    assert len(frames["index"]) == sum(LENGTHS)
    res = runner.invoke(app, ["annotations", "init", "someone/tiny_hil"])
    assert res.exit_code == 0, res.output
    assert (root / "annotations" / INTERVALS_CSV).is_file()  # DATASET/annotations, in the cache
    # A path that exists wins over the cache.
    (elsewhere / "someone" / "tiny_hil").mkdir(parents=True)
    assert LR.resolve_dataset("someone/tiny_hil") == (elsewhere / "someone" / "tiny_hil").resolve()


def test_a_repo_id_not_in_the_cache_says_it_is_never_downloaded(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["annotations", "init", "nobody/absent"])
    assert res.exit_code == 2, res.output
    line = res.stderr.strip().splitlines()[0]
    assert line.startswith("error: dataset nobody/absent: no such directory")
    assert str(tmp_path / "home" / "nobody" / "absent") in line and "never downloads" in line
    assert "Traceback" not in res.output


def test_lerobot_home_is_lerobots(tmp_path):
    """The cache folder written out in the formats layer is lerobot's own constant, down the
    whole default chain (no HF_LEROBOT_HOME, no HF_HOME: XDG_CACHE_HOME/huggingface/lerobot)."""
    env = {"XDG_CACHE_HOME": str(tmp_path / "xdg")}
    clean = {
        k: v
        for k, v in os.environ.items()
        if k not in ("HF_HOME", "XDG_CACHE_HOME", "HF_LEROBOT_HOME")
    }
    code = (
        "from lerobot.utils.constants import HF_LEROBOT_HOME as h\n"
        "from vfjax.formats.lerobot import lerobot_home\n"
        "print(h, lerobot_home(), sep='\\n')"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env={**clean, **env}, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr
    theirs, ours = out.stdout.split()
    assert theirs == ours
