"""experiments/exp_bf16_encoder.py end to end: a real store, a real run, a real bf16 re-extract.

The shared G1 set cut to its first three episodes (its own files, copied; a whole-set
extraction takes minutes on a small CPU), encoded at test size with a random-initialised
ViT-S/16 as tests/test_own_robot.py does, fixture annotations (episode 2 fails, 0 and 1
succeed; the test's own, not a claim about those episodes) and a tiny paper-live run validated
on episodes 1 and 2; then the script re-encodes the store in bf16 (CPU autocast) and compares.
"""

import csv
import json
import shutil

import pytest
from g1 import G1
from toy import run

from experiments import exp_bf16_encoder

N_EPISODES = 3


def _first_episodes(src, dst, n):
    """A LeRobot v2.1 dataset of the first `n` episodes of `src`: its files, its meta cut."""
    (dst / "meta").mkdir(parents=True)
    for sub in ("data", "videos"):
        for f in sorted((src / sub).rglob("episode_*")):
            if int(f.stem.removeprefix("episode_")) < n:
                (dst / f.relative_to(src)).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy(f, dst / f.relative_to(src))
    for name in ("episodes.jsonl", "episodes_stats.jsonl"):
        lines = (src / "meta" / name).read_text().splitlines()[:n]
        (dst / "meta" / name).write_text("\n".join(lines) + "\n")
    shutil.copy(src / "meta" / "tasks.jsonl", dst / "meta" / "tasks.jsonl")
    info = json.loads((src / "meta" / "info.json").read_text())
    episodes = (dst / "meta" / "episodes.jsonl").read_text().splitlines()
    lengths = [json.loads(line)["length"] for line in episodes]
    info.update(total_episodes=n, total_frames=sum(lengths), total_videos=n,
                splits={"train": f"0:{n}"})  # fmt: skip
    (dst / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    return dst


def _annotate(ann, episodes):
    """Over `vf annotations init`'s template: 0 and 1 succeeded, 2 failed 3 s before its end."""
    rows = list(csv.DictReader((ann / "intervals.csv").open()))
    for r in rows:
        r["outcome"] = "failure" if r["episode"] == "2" else "success"
        r["reason"] = "dropped the bottle" if r["episode"] == "2" else ""
    with (ann / "intervals.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    t_fail = round(episodes[2].duration_s - 3.0, 2)
    (ann / "failures.csv").write_text(
        f"episode,t_fail,stages_done,reason\n2,{t_fail},,dropped the bottle\n"
    )


@pytest.mark.slow
@pytest.mark.parametrize(
    "rerun",
    [pytest.param(True, marks=pytest.mark.long, id="and-rerun"), pytest.param(False, id="once")],
)
def test_bf16_revalidation_of_a_run(shared_dir, tmp_path, capsys, rerun):
    """One re-validation, then (long form) a second call that reuses the bf16 store on held-out
    episodes of an experiment, then the refusal of a bf16 run. The short form leaves out the
    second call: another `vf extract` process and two more evaluations, the resume of a store
    that tests/test_extract_cli.py checks on its own."""
    from vfjax.formats.lerobot import read_lerobot_episodes
    from vfjax.formats.store import open_store

    ok = lambda res: res.exit_code == 0 or pytest.fail(res.output)  # noqa: E731
    data = _first_episodes(shared_dir / G1, tmp_path / "g1", N_EPISODES)
    ann, task = tmp_path / "annotations", tmp_path / "task.toml"
    ok(run("views", "init", data, "--out", tmp_path / "views.toml"))
    ok(run("task", "init", "--out", task, "--name", "pick-bottle", "--stages", "reach,grasp,lift"))
    ok(run("annotations", "init", data, "--annotations", ann))
    _annotate(ann, read_lerobot_episodes(data))
    store = tmp_path / "store"
    ok(run("extract", f"{data}=rollout", "--views", tmp_path / "views.toml", "--out", store,
           "--random-init", "--encoder-size", "vit-s16", "--resolution", "32",
           "--batch-size", "16"))  # fmt: skip
    small = ["--set", "train.max_epochs=1", "--set", "train.warmup_epochs=0",
             "--set", "model.d_model=32", "--set", "model.n_heads=2", "--set", "model.n_layers=1",
             "--set", "model.seq_len=8", "--set", "train.batch_size=32"]  # fmt: skip
    run_dir = tmp_path / "run"
    ok(run("train", store, "--out", run_dir, "--config", "paper-live", "--annotations", ann,
           "--task-file", task, "--val-episode", "1", "--val-episode", "2", *small))  # fmt: skip
    capsys.readouterr()

    out = tmp_path / "bf16"
    summary = exp_bf16_encoder.main(["--run", str(run_dir), "--out", str(out)])
    first = capsys.readouterr().out
    report = (out / "report.md").read_text()
    assert "already complete" not in first and summary["bf16_store_reused"] is False
    cos = summary["cosine"]
    assert cos["same_rows"] and "the same" in report
    assert 0.9 < cos["mean"] <= 1.0 and cos["min"] <= cos["mean"]
    assert set(cos["per_view"]) == {"cam_high", "cam_high_roi"}
    fs32, fs16 = open_store(store), open_store(out / "store-bf16")
    assert fs32.meta["encoder"]["compute_dtype"] == "float32"
    assert fs16.meta["encoder"]["compute_dtype"] == "bfloat16-autocast"
    assert fs16.n_rows == fs32.n_rows
    metrics = summary["metrics"]
    assert metrics["float32"]["split"] == metrics["bf16"]["split"] == "val"
    assert metrics["float32"]["episodes"]["evaluated"] == 2
    for name in ("float32", "bf16"):
        d = metrics[name]["detection"]
        assert d["auroc"] is not None and f"{d['auroc']:.3f}" in report
        assert (out / f"eval-{name}" / "metrics.json").is_file()
    assert "0.99994" in report and "0.943 -> 0.942" in report

    if rerun:
        _rerun(run_dir, out, tmp_path, capsys)
    _refused(run_dir, out, tmp_path, capsys)


def _rerun(run_dir, out, tmp_path, capsys):
    # Run again: the complete bf16 store is kept, `vf extract` says so. Here on an
    # experiment's held-out episodes (its summary.json), as the paper's check is run on
    # exp_hil.py's held-out HIL set.
    (tmp_path / "summary.json").write_text(json.dumps({"heldout": [0]}))
    summary = exp_bf16_encoder.main([
        "--run", str(run_dir), "--out", str(out), "--members", "0",
        "--heldout-from", str(tmp_path / "summary.json"),
    ])  # fmt: skip
    assert "already complete" in capsys.readouterr().out and summary["bf16_store_reused"]
    assert "(already complete, reused)" in (out / "report.md").read_text()
    for name in ("float32", "bf16"):
        m = summary["metrics"][name]
        assert m["split"] == "heldout" and m["episodes"]["evaluated"] == 1
    assert "Evaluated on the held-out episodes of " in (out / "report.md").read_text()


def _refused(run_dir, out, tmp_path, capsys):
    # A run whose store is bf16 already is refused: one line naming the store, exit code 2.
    bf16_run = tmp_path / "run-bf16"
    shutil.copytree(run_dir, bf16_run)
    assets = json.loads((bf16_run / "assets.json").read_text())
    assets["store"] = {"url": str(out / "store-bf16")}  # the header is then read from the store
    (bf16_run / "assets.json").write_text(json.dumps(assets))
    with pytest.raises(SystemExit) as e:
        exp_bf16_encoder.main(["--run", str(bf16_run), "--out", str(tmp_path / "again")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "store-bf16" in err[0]
    assert "bfloat16-autocast" in err[0]
