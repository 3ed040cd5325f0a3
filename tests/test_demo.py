"""A miniature `vf demo`, end to end: every artefact of the job exists and parses."""

import json

import matplotlib.image
import pyarrow.parquet as pq
import pytest

from vfjax.demo import Demo, DemoSize, run_demo


@pytest.mark.slow
@pytest.mark.torch
def test_a_miniature_demo_makes_every_artefact(tmp_path):
    lines = []
    size = DemoSize(episodes=8, height=96, width=128, epochs=2, n_boot=20, replay_speed=0)
    report = run_demo(Demo(tmp_path / "demo", size, log=lines.append))
    out = tmp_path / "demo"
    text = report.read_text()
    assert "The encoder was random-initialised" in text
    assert "## The steps (run them on your own LeRobot dataset)" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["random_init"] is True
    names = [s["name"] for s in summary["steps"]]
    assert names == ["sim", "extract", "train", "eval", "weights-vf-mask", "weights-awr",
                     "export", "serve", "replay"]  # fmt: skip
    metrics = json.loads((out / "run" / "eval" / "metrics.json").read_text())
    assert metrics["alert"]["threshold"] is not None
    preds = pq.read_table(out / "run" / "eval" / "predictions.parquet")
    assert preds.num_rows == json.loads((out / "store" / "meta.json").read_text())["n_rows"]
    for scheme in ("vf-mask", "awr"):
        side = pq.read_table(out / f"weights-{scheme}.parquet")
        assert {"index", "episode_index", "frame_index", "weight"} <= set(side.column_names)
        assert json.loads((out / f"weights-{scheme}.summary.json").read_text())["p_eff"] > 0
    assert (out / "export" / "model.safetensors").stat().st_size > 0
    config = json.loads((out / "export" / "config.json").read_text())
    assert config
    answers = pq.read_table(out / "replay" / "answers.parquet")
    assert answers.num_rows > 0
    for png in (out / "replay" / "monitor.png", out / "run" / "eval" / "signatures.png"):
        assert matplotlib.image.imread(png).ndim == 3
    # Run again: every step is skipped, the report is rewritten.
    lines.clear()
    run_demo(Demo(out, size, log=lines.append))
    assert sum("skipped" in line for line in lines) == 9
