"""The binary-only ablation (experiments/exp_binary_only.py) on a toy store: both arms on the
segment labels, the binary-only arm without L_mc and with its checkpoints kept by V_bin's
validation loss, scored on held-out rollouts that neither train nor select a model."""

import csv
import json

import numpy as np
import pytest
from toy import toy_annotations, toy_corpus, toy_store

from experiments import exp_binary_only as X


def test_the_arms_differ_in_the_mc_loss_and_the_checkpoint_figure_only():
    # the dual arm says its own settings, so that a base configuration without L_mc cannot
    # turn it into a second binary-only arm
    assert X.arm_overrides("dual") == [
        "labels.vbin_route=intervals", "train.mc_weight=1", "train.select_on=val_mse",
    ]  # fmt: skip
    assert X.arm_overrides("binary-only") == [
        "labels.vbin_route=intervals", "train.mc_weight=0", "train.select_on=val_loss_bin",
    ]  # fmt: skip


@pytest.mark.slow
def test_both_arms_on_held_out_rollouts(tmp_path):
    corpus, anns = toy_corpus()
    toy_store(tmp_path / "store", corpus)
    ann_dir = toy_annotations(tmp_path / "annotations", corpus, anns)
    out = tmp_path / "exp"
    X.main([
        "--store", str(tmp_path / "store"), "--out", str(out), "--config", "tiny",
        "--annotations", str(ann_dir), "--epochs", "3", "--n-boot", "20", "--seeds", "2",
    ])  # fmt: skip
    summary = json.loads((out / "summary.json").read_text())
    heldout, val = set(summary["heldout"]), set(summary["val"])
    rollouts = {r.episode for r in corpus.episodes if r.source == "rollout"}
    assert heldout <= rollouts and heldout and not heldout & val
    for arm, weight, on in (("dual", 1.0, "val_mse"), ("binary-only", 0.0, "val_loss_bin")):
        run = out / f"sweep-{arm}" / "seeds" / "chunk-0"
        cfg = json.loads((run / "config.json").read_text())
        assert (cfg["train"]["mc_weight"], cfg["train"]["select_on"]) == (weight, on)
        assert cfg["labels"]["vbin_route"] == "intervals"
        split = json.loads((run / "assets.json").read_text())["split"]
        assert not set(split["train"]) & heldout and set(split["val"]) == val
        # each member's kept epoch is the one of lowest figure the arm selects on
        with (run / "history.csv").open() as f:
            rows = list(csv.DictReader(f))
        kept = [r for r in summary["members"] if r[0] == arm]
        for m, r in enumerate(kept):
            mine = [float(h[on]) for h in rows if int(h["member"]) == m]
            assert r[8] == int(np.argmin(mine)) + 1
    assert [r[0] for r in summary["members"]] == ["dual", "dual", "binary-only", "binary-only"]
    assert all(0 <= r[2] <= 1 and 0 <= r[3] <= 1 for r in summary["members"])  # AP, AUROC
    # the paired estimate is the difference of the two ensembles' own figures
    for key, figure in (("diff_ap", "average_precision"), ("diff_auroc", "auroc")):
        est, lo, hi = summary[key]
        ens = [summary[arm]["detection"][figure] for arm in ("dual", "binary-only")]
        assert est == pytest.approx(ens[0] - ens[1], abs=1e-12)
        assert np.isnan(lo) or lo <= hi
    report = (out / "report.md").read_text()
    assert report.count("dual minus binary-only") == 2
