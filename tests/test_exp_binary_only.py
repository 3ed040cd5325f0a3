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
    by_seed = summary["seed_tests_ap"]
    ap = {(r[0], r[1]): r[2] for r in summary["members"]}
    assert by_seed["differences"] == pytest.approx(
        [ap[("binary-only", s)] - ap[("dual", s)] for s in (0, 1)]
    )
    assert f"paired t-test t = {by_seed['paired_t']:.2f}, df 1" in report


def test_the_seed_tests_are_students_paired_t_and_welchs():
    # The page's rounded differences (binary-only minus dual AP: +0.009, +0.008, +0.004): mean
    # 0.007, sd 0.002646, t = 0.007 / (0.002646 / sqrt 3) = 4.583, df 2, two-sided p = 0.0445.
    rows = [["dual", s, a, 0.5] for s, a in enumerate((0.950, 0.940, 0.930))]
    rows += [["binary-only", s, a, 0.5] for s, a in enumerate((0.959, 0.948, 0.934))]
    t = X.seed_tests(rows)
    assert t["differences"] == pytest.approx([0.009, 0.008, 0.004])
    assert t["paired_t"] == pytest.approx(4.583, abs=1e-3) and t["paired_df"] == 2
    assert t["paired_p"] == pytest.approx(0.0445, abs=5e-4)
    # Welch, unpaired: means 0.947 vs 0.940, variances 1.63e-4 and 1e-4 over 3 each
    se = np.sqrt((np.var([0.959, 0.948, 0.934], ddof=1) + np.var([0.95, 0.94, 0.93], ddof=1)) / 3)
    assert t["welch_t"] == pytest.approx(0.007 / se, rel=1e-6)
    assert 0.4 < t["welch_p"] < 0.6
