"""Table III's two recipes (experiments/exp_label_ablation.py) on a toy store: the paper's
legacy single-head recipe and the dual head, scored on held-out rollouts that neither train
nor select a model."""

import json

import numpy as np
import pytest
from toy import toy_annotations, toy_corpus, toy_store

from experiments import exp_label_ablation as X


def test_the_legacy_recipe_is_paper_label_ablations_settings():
    assert X.recipe_overrides("paper") == [
        "labels.bin_target=episode", "labels.vbin_route=single-point",
        "labels.use_takeovers=false", "train.beta=0.1", "model.seq_len=32",
        "train.select_on=val_mse_mc_smooth",
    ]  # fmt: skip
    # both recipes keep checkpoints by the MSE on the MC-smooth target, the paper's original one;
    # the dual head on the legacy labels and window: the second head's recipe is the one variable
    assert X.recipe_overrides("dual") == [
        "labels.vbin_route=single-point", "labels.use_takeovers=false", "model.seq_len=32",
        "train.select_on=val_mse_mc_smooth",
    ]  # fmt: skip


@pytest.mark.slow
def test_both_recipes_on_held_out_rollouts(tmp_path):
    corpus, anns = toy_corpus()
    toy_store(tmp_path / "store", corpus)
    ann_dir = toy_annotations(tmp_path / "annotations", corpus, anns)
    out = tmp_path / "exp"
    X.main([
        "--store", str(tmp_path / "store"), "--out", str(out), "--config", "tiny",
        "--annotations", str(ann_dir), "--epochs", "2", "--n-boot", "0",
        "--set", "model.seq_len=8",
    ])  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    heldout, val = set(summary["heldout"]), set(summary["val"])
    rollouts = {r.episode for r in corpus.episodes if r.source == "rollout"}
    # the toy's takeover episodes (every fourth) are HIL episodes: in no split at all
    hil = {r.episode for r in corpus.episodes if r.episode % 4 == 3}
    assert set(summary["hil_left_out"]) == hil
    rollouts -= hil
    assert heldout <= rollouts and len(heldout) == 4 and not heldout & val  # 2 + 2, by outcome
    for recipe, beta, target in (("paper", 0.1, "episode"), ("dual", 1.0, "frames")):
        run = out / f"sweep-{recipe}" / "shapes" / "chunk-0"
        cfg = json.loads((run / "config.json").read_text())
        assert (cfg["train"]["beta"], cfg["labels"]["bin_target"]) == (beta, target)
        assert cfg["model"]["seq_len"] == 32  # the legacy window, both recipes
        assert cfg["labels"]["vbin_route"] == "single-point" and not cfg["labels"]["use_takeovers"]
        split = json.loads((run / "assets.json").read_text())["split"]
        assert not set(split["train"]) & heldout and set(split["val"]) == val
        assert not (set(split["train"]) | set(split["val"]) | heldout) & hil
        rows = summary["recipes"][recipe]["measured"]
        assert [r[0] for r in rows] == list(X.PAPER)
        assert all(np.isfinite(r[3]) and 0 <= r[4] <= 1 for r in rows)  # rollout MAE, mean V
        assert cfg["train"]["select_on"] == "val_mse_mc_smooth"
        smooth = rows[0]  # MC-smooth: its own target is the criterion's
        assert smooth[8] == pytest.approx(smooth[1], rel=1e-6)
        assert all(np.isfinite(r[8]) for r in rows)
    report = (out / "report.md").read_text()
    assert "legacy single-head recipe" in report and "dual-head recipe" in report
