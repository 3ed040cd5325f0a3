"""`vf extract` then `vf train` on the real v2.1 dataset: the job's middle, end to end.

The store is the shared G1 set's test-size extraction, made once per run (tests/g1.py).
"""

import csv
import json

import pyarrow.parquet as pq
import pytest
from g1 import g1_store_fixture  # noqa: F401  (the g1_store fixture)
from toy import run


@pytest.fixture
def store(g1_store):
    return g1_store


@pytest.mark.slow
def test_train_on_an_extracted_store_learns_and_keeps_its_best(store, tmp_path):
    ann = tmp_path / "annotations"
    ann.mkdir()
    (ann / "failures.csv").write_text(
        "episode,t_fail,stages_done,reason\n3,6.0,2,dropped the bottle\n7,4.0,1,missed the grasp\n"
    )
    args = [
        "train", store, "--out", tmp_path / "run", "--config", "tiny", "--annotations", ann,
        "--set", "train.max_epochs=6", "--set", "train.lr=0.002", "--set", "data.task=insertion",
        "--set", "train.patience=6",
    ]  # fmt: skip
    res = run(*args)
    assert res.exit_code == 0, res.output
    assert "RANDOM-INITIALISED" in res.output  # the report repeats which encoder made the store
    assert "best val MSE" in res.output
    rows = list(csv.DictReader((tmp_path / "run" / "history.csv").open()))
    assert len(rows) == 6
    losses = [float(r["loss"]) for r in rows]
    mse = [float(r["val_mse"]) for r in rows]
    assert losses[-1] < losses[0] and min(mse) < mse[0]
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["model"]["n_views"] == 2 and config["model"]["view_dim"] == 384
    assets = json.loads((tmp_path / "run" / "assets.json").read_text())
    assert assets["store"]["meta"]["encoder"]["random_init"] is True
    # An existing run is never overwritten; --resume on a finished run has nothing left to do.
    res = run(*args)
    assert res.exit_code == 2 and "--resume" in res.output
    res = run(*args, "--resume")
    assert res.exit_code == 0 and "resuming" in res.output
    assert len(list(csv.DictReader((tmp_path / "run" / "history.csv").open()))) == 6
    # vf eval finds the store and the annotations through the run, and writes every artefact.
    res = run("eval", tmp_path / "run", "--n-boot", "20")
    assert res.exit_code == 0, res.output
    assert "random-initialised" in res.output and "report:" in res.output
    out = tmp_path / "run" / "eval"
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["value"]["mse"] == pytest.approx(min(mse), rel=1e-4)
    assert metrics["encoder"].startswith("dinov3-vit-s16 RANDOM-INITIALISED")
    table = pq.read_table(out / "predictions.parquet")
    assert table.num_rows == json.loads((store / "meta.json").read_text())["n_rows"]
    assert "The encoder was random-initialised" in (out / "report.md").read_text()
    assert all((out / f"{p}.png").stat().st_size > 0 for p in ("overlays", "signatures", "pr_roc"))


@pytest.mark.slow  # its store is the G1 extraction
def test_train_names_a_bad_annotation_row(store, tmp_path):
    ann = tmp_path / "annotations"
    ann.mkdir()
    (ann / "failures.csv").write_text("episode,t_fail,stages_done,reason\n3,999,2,dropped\n")
    res = run("train", store, "--out", tmp_path / "run", "--config", "tiny", "--annotations", ann)
    assert res.exit_code == 2
    assert "failures.csv:2: episode 3: t_fail 999.0 s is outside the episode" in res.output
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_sweep_of_the_five_label_shapes_writes_its_results_table(store, tmp_path):
    ann = tmp_path / "annotations"
    ann.mkdir()
    (ann / "failures.csv").write_text("episode,t_fail,stages_done,reason\n3,6.0,2,dropped\n")
    res = run(
        "sweep", store, "--out", tmp_path / "sweep", "--sweep", "label-ablation", "--config", "tiny",
        "--annotations", ann, "--set", "train.max_epochs=2", "--set", "data.task=insertion",
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    rows = list(csv.DictReader((tmp_path / "sweep" / "results.csv").open()))
    assert [r["shape"] for r in rows] == [
        "mc-smooth",
        "outcome-scaled",
        "cliff",
        "c-linear",
        "c-late",
    ]
    assert all(int(r["best_epoch"]) >= 1 for r in rows)
    assert "Lowest validation MSE" in (tmp_path / "sweep" / "results.md").read_text()
    # vf eval on the sweep: each run's report, then one table of the five members.
    res = run("eval", tmp_path / "sweep", "--n-boot", "0")
    assert res.exit_code == 0, res.output
    evaluated = list(csv.DictReader((tmp_path / "sweep" / "eval" / "results.csv").open()))
    assert [r["shape"] for r in evaluated] == [r["shape"] for r in rows]
    assert (tmp_path / "sweep" / "eval" / "sweep.png").stat().st_size > 0
    # Members that differ in their label shape get a report each, and an index links them.
    run_eval = tmp_path / "sweep" / "shapes" / "chunk-0" / "eval"
    index = (run_eval / "report.md").read_text()
    assert "| 2 | cliff |" in index and "(member-2/report.md)" in index
    assert "member 2 (label_shape cliff)" in (run_eval / "member-2" / "report.md").read_text()
    res = run(
        "sweep", store, "--out", tmp_path / "sweep", "--sweep", "label-ablaton", "--config", "tiny"
    )
    assert res.exit_code == 2 and "did you mean 'label-ablation'" in res.output


@pytest.mark.parametrize(
    ("flags", "problem"),
    [
        (["--coordinator", "127.0.0.1:1"], "go together, with --distributed"),
        (["--distributed", "--coordinator", "127.0.0.1:1", "--num-processes", "2"], "go together"),
        (
            ["--distributed", "--coordinator", "h:1", "--num-processes", "2", "--process-id", "2"],
            "--process-id must be within 0..1, got 2",
        ),
        (
            ["--distributed", "--coordinator", "h:1", "--num-processes", "0", "--process-id", "0"],
            "--num-processes must be >= 1",
        ),
    ],
)
def test_sweep_names_bad_distributed_flags_before_starting_jax(tmp_path, flags, problem):
    res = run("sweep", tmp_path / "store", "--out", tmp_path / "s", "--sweep", "seeds", *flags)
    assert res.exit_code == 2 and problem in res.output, res.output
    assert not (tmp_path / "s").exists()
