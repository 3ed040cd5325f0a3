"""`vf filter`: a LeRobot dataset without the episodes the critic scores badly, written by
lerobot's own dataset tools and loaded back by lerobot's `LeRobotDataset`.

A tiny v3.0 dataset from lerobot's writer (`tests/tiny_lerobot.py`: frame k of episode e has
state (e, k, ...), so the new dataset's frames say which source episode they came from) and
predictions in `vf eval`'s format (`tests/toy.py`'s writer) with a hand-made critic
answering every 5 frames (0.5 s at 10 fps):

| episode | frames | takeover | p_fail (samples at or above 0.7)   | final V_mc |
|---|---|---|---|---|
| 0 | 20 | no          | one sample, frame 5 (a blip)        | 0.9 |
| 1 | 25 | from 12     | frames 5, 10 (before the takeover)  | 0.8 |
| 2 | 30 | no          | frames 10, 15, 20                   | 0.3 |
| 3 | 20 | from 12     | none                                | 0.2 |
"""

import hashlib
import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from toy import write_predictions
from typer.testing import CliRunner

from vfjax.cli import app

LENGTHS = (20, 25, 30, 20)
ALERTS = {0: (5,), 1: (5, 10), 2: (10, 15, 20), 3: ()}  # episode -> frames with p_fail 0.8
FINAL_V = {0: 0.9, 1: 0.8, 2: 0.3, 3: 0.2}
REPORT = "meta/valueformer_filter.json"


def _predictions(path: Path, takeover, lengths=LENGTHS, skip=()) -> Path:
    """`vf eval`'s predictions file, with the critic of the table above."""
    write_predictions(path, lengths, takeover, skip=skip)
    t = pq.read_table(path)
    e, k = t["episode_index"].to_numpy(), t["frame_index"].to_numpy()
    p_fail = np.array(
        [0.8 if fr in ALERTS.get(ep, ()) else 0.1 for ep, fr in zip(e, k, strict=True)]
    )
    v_mc = np.array([FINAL_V.get(ep, 0.5) for ep in e])  # flat: the final V_mc throughout
    for name, values in (("p_fail", p_fail), ("v_bin", 1 - p_fail), ("v_mc", v_mc)):
        t = t.set_column(t.schema.get_field_index(name), name, pa.array(values, pa.float32()))
    pq.write_table(t, path)
    return path


def _digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    pytest.importorskip("lerobot")
    import tiny_lerobot as tiny

    base = tmp_path_factory.mktemp("filter")
    # 64 px: lerobot re-encodes the shared video file with SVT-AV1, which needs more than 16 px
    root = tiny.write_v30(base / "ds", lengths=LENGTHS, cameras=("cam_high",), size=(64, 64))
    run = base / "run"
    _predictions(run / "eval" / "predictions.parquet", tiny.takeover)
    alert = {"threshold": 0.7, "rule": "matched-fpr", "sustain_samples": 2}
    (run / "eval" / "metrics.json").write_text(json.dumps({"alert": alert}))
    return root, run, tiny


def _vf(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def _refused(res, *fragments):
    assert res.exit_code == 2, res.output
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), res.stderr
    assert "Traceback" not in res.output
    for text in fragments:
        assert text in lines[0], lines[0]


def _loaded(out: Path):
    """The new dataset as lerobot loads it: episode count, and per episode of it the source
    episode its frames came from (state[0]) and its frame count."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.video_utils import _default_decoder_cache

    # lerobot keeps one open decoder per video path for the process: drop those of an output
    # that --force has since replaced
    _default_decoder_cache.clear()
    ds = LeRobotDataset("local/filtered", root=out)
    state = np.stack(ds.hf_dataset["observation.state"])
    ep = np.asarray(ds.hf_dataset["episode_index"])
    frames = {int(e): (int(state[ep == e, 0][0]), int((ep == e).sum())) for e in np.unique(ep)}
    assert np.all(state[:, 1] == np.asarray(ds.hf_dataset["frame_index"]))
    assert tuple(ds[len(ds) - 1]["observation.images.cam_high"].shape) == (3, 64, 64)  # decodes
    return ds.meta.total_episodes, ds.num_frames, frames


def test_alerted_episodes_are_dropped_and_lerobot_loads_the_rest(data, tmp_path):
    root, run, _ = data
    before = _digest(root)
    out = tmp_path / "filtered"
    res = _vf("filter", run, "--dataset", root, "--out", out)
    assert res.exit_code == 0, res.output
    assert "p_fail >= 0.7 for 2 sample(s) in a row" in res.stdout
    assert "episode 2: drop: sustained alert from 1.5 s (alerting on 2 of 6 samples" in res.stdout
    assert "episode 1: keep: sustained alert from 1.0 s" in res.stdout
    assert "kept: it has takeover frames (--drop-takeovers drops it)" in res.stdout
    assert "episode 0:" not in res.stdout  # a one-sample blip is no alert: kept, not listed
    assert "dropped 1 of 4 episodes (30 of 95 frames)" in res.stdout
    # lerobot loads it: the kept episodes, renumbered, with exactly their frames
    assert _loaded(out) == (3, 65, {0: (0, 20), 1: (1, 25), 2: (3, 20)})
    report = json.loads((out / REPORT).read_text())
    assert report["dropped"] == [2] and report["n_frames_dropped"] == 30
    assert report["rule"]["threshold"] == 0.7 and report["rule"]["sustain_samples"] == 2
    assert report["rule"]["threshold_source"] == str(run / "eval" / "metrics.json")
    eps = {r["episode_index"]: r for r in report["episodes"]}
    assert [eps[e]["new_episode_index"] for e in range(4)] == [0, 1, None, 2]
    assert [eps[e]["flagged"] for e in range(4)] == [False, True, True, False]
    assert eps[2]["first_alert_s"] == 1.5 and eps[2]["alert_samples"] == 2
    assert eps[0]["max_p_fail"] == pytest.approx(0.8) and eps[0]["alert_samples"] == 0
    assert _digest(root) == before  # the source is only read

    # an existing output needs --force; low-progress with --drop-takeovers replaces it
    _refused(_vf("filter", run, "--dataset", root, "--out", out), f"{out} exists", "--force")
    args = ["--drop", "low-progress", "--threshold", "0.5", "--drop-takeovers", "--force"]
    res = _vf("filter", run, "--dataset", root, "--out", out, *args)
    assert res.exit_code == 0, res.output
    assert "episode 3: drop: final V_mc 0.20 < 0.5" in res.stdout
    assert _loaded(out) == (2, 45, {0: (0, 20), 1: (1, 25)})
    assert json.loads((out / REPORT).read_text())["dropped"] == [2, 3]
    # nothing flagged: still a dataset to train on, every episode (lerobot's split_dataset)
    res = _vf("filter", run, "--dataset", root, "--out", out, "--threshold", "0.9", "--force")
    assert res.exit_code == 0, res.output
    assert "dropped 0 of 4 episodes" in res.stdout
    assert _loaded(out) == (4, 95, {e: (e, n) for e, n in enumerate(LENGTHS)})
    assert _digest(root) == before


def test_dry_run_and_unscored_episodes(data, tmp_path):
    root, run, tiny = data
    out = tmp_path / "filtered"
    res = _vf("filter", run, "--dataset", root, "--out", out, "--drop", "low-progress", "--dry-run")
    assert res.exit_code == 0, res.output
    assert "episode 2: drop: final V_mc 0.30 < 0.5" in res.stdout
    assert "episode 3: keep: final V_mc 0.20 < 0.5; kept: it has takeover" in res.stdout
    assert "dry run: nothing written" in res.stdout and not out.exists()
    preds = _predictions(tmp_path / "p.parquet", tiny.takeover, skip=(1, 3))
    args = ["filter", preds, "--dataset", root, "--out", out, "--dry-run", "--threshold", "0.7"]
    _refused(_vf(*args), "2 episode(s) of dataset", "have no predictions: 1, 3", "--keep-unscored")
    res = _vf(*args, "--keep-unscored")
    assert res.exit_code == 0, res.output
    assert "episode 1: keep: no predictions; kept (--keep-unscored)" in res.stdout


def test_errors_are_one_line_naming_the_file_or_episode(data, tmp_path):
    root, run, tiny = data
    out = tmp_path / "out"
    empty = tmp_path / "run-without-eval"
    empty.mkdir()
    _refused(
        _vf("filter", empty, "--dataset", root, "--out", out),
        str(empty / "eval" / "predictions.parquet"),
        "no predictions file",
    )
    other = _predictions(tmp_path / "other.parquet", tiny.takeover, lengths=(20, 35, 30, 20))
    _refused(
        _vf("filter", other, "--dataset", root, "--out", out, "--threshold", "0.7"),
        "episode 1 frame 25",
        "does not match the dataset's frames",
    )
    # no metrics.json beside the predictions: the alert threshold must be given
    bare = _predictions(tmp_path / "bare" / "predictions.parquet", tiny.takeover)
    _refused(
        _vf("filter", bare, "--dataset", root, "--out", out),
        str(bare.parent / "metrics.json"),
        "--threshold",
    )
    _refused(_vf("filter", run, "--dataset", root, "--out", root / "sub"), "never modified")
    _refused(_vf("filter", run, "--dataset", root, "--out", out, "--drop", "alertd"), "alerted?")
    everything = ["--drop", "low-progress", "--threshold", "1", "--drop-takeovers", "--dry-run"]
    _refused(_vf("filter", run, "--dataset", root, "--out", out, *everything), "every episode")
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "a.txt").write_text("mine")
    _refused(
        _vf("filter", run, "--dataset", root, "--out", tmp_path / "notes", "--force"),
        "is not a LeRobot dataset",
    )
    v21 = tiny.write_v2(tmp_path / "v21", lengths=(12, 9), size=(16, 16))
    _refused(_vf("filter", run, "--dataset", v21, "--out", out), "v2.1 dataset", "convert it first")
    assert not out.exists()
