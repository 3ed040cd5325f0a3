"""A miniature `vf demo`, end to end: every artefact of the job exists and parses."""

import json
import re
import sys

import matplotlib.image
import pyarrow.parquet as pq
import pytest

from vfjax.cli.demo import Demo, DemoError, DemoSize, Step, run_demo

# The short form: 32 x 40 px frames at 2 frames/s (one frame per 0.5-s row), so that simulation,
# AV1 encoding, decoding and the encoder's forward passes are small; eight episodes, the fewest
# `vf demo` takes, so that every kind the validation split holds out has two. The long form:
# 96 x 128 px at the demo's 5 frames/s, the pretrained encoder at a resolution it sees
# something at, and the extraction picking every other frame.
SIZES = [
    pytest.param(DemoSize(episodes=8, height=32, width=40, fps=2, epochs=2, n_boot=20,
                          replay_speed=0), id="short"),
    pytest.param(DemoSize(episodes=8, height=96, width=128, epochs=2, n_boot=20, replay_speed=0),
                 id="full", marks=pytest.mark.long),
]  # fmt: skip


@pytest.mark.slow
@pytest.mark.torch
@pytest.mark.parametrize("size", SIZES)
def test_a_miniature_demo_makes_every_artefact(tmp_path, size):
    lines = []
    report = run_demo(Demo(tmp_path / "demo", size, log=lines.append))
    out = tmp_path / "demo"
    text = report.read_text()
    px = size.height  # a multiple of the encoder's 32-px stride, so its input size
    # No DINOv3 weights: the pretrained EfficientNet-Lite0 that installs with the package, at
    # the frames' height (a multiple of its 32-px stride), and the report says what it is.
    assert "The encoder is efficientnet-lite0, ImageNet-supervised, not the paper's DINOv3" in text
    assert "The encoder was random-initialised" not in text
    assert "## The steps (run them on your own LeRobot dataset)" in text
    summary = json.loads((out / "summary.json").read_text())
    assert summary["random_init"] is False
    assert summary["encoder"].startswith("efficientnet-lite0 weights ")
    assert "ImageNet-1k supervised" in summary["encoder"] and f", {px} px," in summary["encoder"]
    store_meta = json.loads((out / "store" / "meta.json").read_text())
    store_encoder = store_meta["encoder"]
    assert store_encoder["family"] == "efficientnet-lite0" and store_encoder["resolution"] == px
    assert store_meta["sources"][0]["fps"] == size.fps  # the dataset at the size's frame rate
    names = [s["name"] for s in summary["steps"]]
    assert names == ["sim", "extract", "train", "eval", "weights-vf-mask", "weights-awr",
                     "export", "serve", "replay"]  # fmt: skip
    metrics = json.loads((out / "run" / "eval" / "metrics.json").read_text())
    assert metrics["alert"]["threshold"] is not None
    preds = pq.read_table(out / "run" / "eval" / "predictions.parquet")
    assert preds.num_rows == store_meta["n_rows"]
    for scheme in ("vf-mask", "awr"):
        side = pq.read_table(out / f"weights-{scheme}.parquet")
        assert {"index", "episode_index", "frame_index", "weight"} <= set(side.column_names)
        assert json.loads((out / f"weights-{scheme}.summary.json").read_text())["p_eff"] > 0
    assert (out / "export" / "model.safetensors").stat().st_size > 0
    config = json.loads((out / "export" / "config.json").read_text())
    assert config["encoder"]["weights_sha256"] == store_encoder["weights_sha256"]
    assert config["view_dim"] == 1280 and len(config["views"]) == 6
    answers = pq.read_table(out / "replay" / "answers.parquet")
    assert answers.num_rows > 0
    for png in (out / "replay" / "monitor.png", out / "run" / "eval" / "signatures.png"):
        assert matplotlib.image.imread(png).ndim == 3
    # Every file the report links or shows exists.
    for target in re.findall(r"\]\(([^)#]+)\)", text):
        if "://" not in target:
            assert (out / target).exists(), target
    # Run again: every step is skipped, the report is rewritten. (A step cut off, resumed, and
    # every step after it run again: test_a_step_cut_off_resumes_and_every_later_step_runs.)
    lines.clear()
    run_demo(Demo(out, size, log=lines.append))
    assert sum("skipped" in line for line in lines) == 9


def test_a_step_is_current_only_with_the_same_arguments(tmp_path):
    demo = Demo(tmp_path)
    (tmp_path / "logs").mkdir()
    step = Step("eval", ["eval", "RUN", "--n-boot", "500"])
    assert not demo.current(step)  # never ran
    (tmp_path / "logs" / "eval.done").write_text("3.0\n" + json.dumps(step.args) + "\n")
    assert demo.current(step)
    assert not demo.current(Step("eval", ["eval", "RUN", "--n-boot", "50"]))  # other flags
    (tmp_path / "logs" / "eval.done").write_text("3.0\n")  # an older demo's marker: no args
    assert not demo.current(step)
    # The replay's server port changes on every run and does not count.
    replay = ["replay", "D", "--server", "ws://127.0.0.1:5001"]
    (tmp_path / "logs" / "replay.done").write_text("1\n" + json.dumps([*replay[:-1], "..."]))
    assert demo.current(Step("replay", [*replay[:-1], "ws://127.0.0.1:6002"]))
    demo.rerun = True  # an earlier step ran again: everything after it is stale
    assert not demo.current(Step("replay", replay))


def test_a_step_cut_off_resumes_and_every_later_step_runs(tmp_path, monkeypatch):
    # Each step a real process that prints the arguments it was given.
    echo = [sys.executable, "-c", "import sys, json; print(json.dumps(sys.argv[1:]))"]
    monkeypatch.setattr(Demo, "vf", property(lambda self: echo))

    def args_of(demo, name):
        return json.loads((demo.out / "logs" / f"{name}.log").read_text())

    lines = []
    demo = Demo(tmp_path, log=lines.append)
    extract, train, evaluate = (Step(n, [n, "X"]) for n in ("extract", "train", "eval"))
    for step, output in (
        (extract, tmp_path / "store"),
        (train, tmp_path / "run"),
        (evaluate, None),
    ):
        demo.run(step, output=output, resume=["--resume"], force=["--force"])
        (tmp_path / step.name).mkdir(exist_ok=True)  # what the step wrote
    assert args_of(demo, "train") == ["train", "X"]  # nothing there before: neither flag
    # Cut off during training: its marker is missing, its output is there. The next demo skips
    # the extraction, resumes the training and runs the evaluation again.
    (tmp_path / "logs" / "train.done").unlink()
    (tmp_path / "store").mkdir()
    (tmp_path / "run").mkdir()
    again, lines[:] = Demo(tmp_path, log=lines.append), []
    for name, output in (
        ("extract", tmp_path / "store"),
        ("train", tmp_path / "run"),
        ("eval", None),
    ):
        again.run(Step(name, [name, "X"]), output=output, resume=["--resume"], force=["--force"])
    assert [s.skipped for s in again.steps] == [True, False, False]
    assert args_of(again, "train") == ["train", "X", "--resume"]
    assert args_of(again, "eval") == ["eval", "X"]
    # Run with other arguments for the extraction: it starts over, and so does the training.
    third = Demo(tmp_path, log=lines.append)
    third.run(
        Step("extract", ["extract", "Y"]), output=tmp_path / "store", resume=[], force=["--force"]
    )
    third.run(
        Step("train", ["train", "X"]),
        output=tmp_path / "run",
        resume=["--resume"],
        force=["--force"],
    )
    assert args_of(third, "extract") == ["extract", "Y", "--force"]
    assert args_of(third, "train") == ["train", "X", "--force"]


def test_the_demos_encoder_input_size_follows_its_encoder():
    from vfjax.cli.demo import default_resolution

    assert default_resolution("dinov3", True, 120) == 32  # random: meaning at no size
    assert default_resolution("efficientnet-lite0", True, 120) == 32
    assert default_resolution("dinov3", False, 120) == 224
    # The pretrained CNN: the frames' height, up to its 32-px stride; no more pixels than exist.
    assert [default_resolution("efficientnet-lite0", False, h) for h in (96, 120, 480)] == [
        96, 128, 480,
    ]  # fmt: skip


def test_force_deletes_only_a_demo_directory(tmp_path):
    (tmp_path / "thesis.tex").write_text("years of work")
    with pytest.raises(DemoError, match="not a demo's"):
        run_demo(Demo(tmp_path), force=True)
    assert (tmp_path / "thesis.tex").read_text() == "years of work"
