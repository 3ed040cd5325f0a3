"""The paper's binary-only ablation beside the dual head, on a simulated-benchmark store.

Both arms learn V_bin from the same segment labels (`labels.vbin_route=intervals`: the mistake
intervals; every other label setting is the configuration's, the same in both):
- `dual`: the configuration's dual head, L_mc + beta L_bin, each member's checkpoint kept by
  V_mc's validation MSE (the paper's criterion);
- `binary-only`: `paper-binary-only`'s training settings over the same configuration: no L_mc
  (`train.mc_weight=0`), checkpoints and early stopping by the V_bin head's validation BCE
  (`train.select_on=val_loss_bin`).

Each arm trains `--seeds` members (seeds 0..n-1) as one program. Both are scored on a held-out
rollout set that neither trains nor selects a model (`--heldout-fraction` of each rollout kind,
seeded apart from validation, as exp_label_ablation.py does), on p_fail against the per-frame
mistake labels: each member, and each arm's ensemble (the mean of its members' probabilities)
with 95 % bootstrap intervals over the held-out episodes, and a paired bootstrap of the
ensembles' AP and AUROC differences over the same episodes. The paper names this ablation but
reports no number for it; the question it answers here: does learning V_mc beside V_bin help
or hurt the mistake head?

Writes OUT/report.md and OUT/summary.json.

    python experiments/exp_binary_only.py --store STORE --out OUT [--epochs 20] [--seeds 3]
"""

from __future__ import annotations

import sys

import numpy as np

from vfjax import metrics as M
from vfjax.config import get_config, override
from vfjax.data import load_corpus
from vfjax.eval_run import run_inputs
from vfjax.evaluate import detection_frames, evaluate
from vfjax.pipeline import (
    Clock,
    add_heldout_fraction,
    fmt,
    fresh,
    heldout_rollouts,
    inputs,
    parser,
    run_assets,
    table,
    with_split,
    write_report,
)
from vfjax.predict import members_subset, predict
from vfjax.rundir import load_run
from vfjax.sweep import run_sweep
from vfjax.sweeps import Group, Sweep

ARMS = ("dual", "binary-only")


def arm_overrides(arm: str) -> list[str]:
    """The settings an arm puts over the experiment's configuration: both read the segment
    labels; the binary-only arm takes `paper-binary-only`'s training settings (no L_mc, the
    checkpoint by V_bin's validation loss)."""
    t = get_config("paper-binary-only" if arm == "binary-only" else "paper-main").train
    return [
        "labels.vbin_route=intervals",
        f"train.mc_weight={t.mc_weight:g}",
        f"train.select_on={t.select_on}",
    ]


def _episode_frames(pred, episodes) -> list[tuple[np.ndarray, np.ndarray]]:
    """(p_fail, positive) of each held-out episode's scored frames, as evaluation ranks them."""
    return [detection_frames(pred, "heldout", episode=e) for e in episodes]


def paired_difference(a, b, episodes, score, n_boot: int, seed: int = 0):
    """(estimate, low, high) of score(a) - score(b) over `episodes`, the 95 % percentile
    bootstrap resampling the episodes once for both arms (paired: the same frames, the same
    truth; the two runs' labels are the same)."""
    items = list(zip(_episode_frames(a, episodes), _episode_frames(b, episodes), strict=True))
    for (_, pa), (_, pb) in items:
        assert np.array_equal(pa, pb), "the arms were scored against different truths"

    def stat(sample):  # NaN where a resample leaves the score undefined (the scores say)
        pos = np.concatenate([x[0][1] for x in sample])
        sa = np.concatenate([x[0][0] for x in sample])
        sb = np.concatenate([x[1][0] for x in sample])
        return score(sa, pos) - score(sb, pos)

    return M.bootstrap_ci(items, stat, n_boot=n_boot, seed=seed)


def seed_tests(member_rows, column: int = 2) -> dict:
    """The arms compared over seeds (member rows: arm, seed, AP, ...): binary-only minus dual of
    the same seed, its mean, the paired t-test over the seeds (scipy's `ttest_rel`) and, with
    the pairing ignored, Welch's unequal-variance t-test (`ttest_ind(equal_var=False)`). These
    take in the seed-to-seed spread that the paired bootstrap over episodes holds fixed."""
    from scipy import stats

    by = {arm: {r[1]: r[column] for r in member_rows if r[0] == arm} for arm in ARMS}
    seeds = sorted(set(by["dual"]) & set(by["binary-only"]))
    a = np.array([by["binary-only"][s] for s in seeds], float)
    b = np.array([by["dual"][s] for s in seeds], float)
    out = {
        "seeds": seeds,
        "differences": (a - b).tolist(),
        "mean_difference": float(np.mean(a - b)),
    }
    if len(seeds) >= 2:
        paired, welch = stats.ttest_rel(a, b), stats.ttest_ind(a, b, equal_var=False)
        out |= {"paired_t": float(paired.statistic), "paired_p": float(paired.pvalue),
                "paired_df": len(seeds) - 1, "welch_t": float(welch.statistic),
                "welch_p": float(welch.pvalue)}  # fmt: skip
    return out


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--seeds", type=int, default=3, help="members per arm (seeds 0..n-1)")
    add_heldout_fraction(p, "detection")
    args = p.parse_args(argv)
    clock = Clock()
    out = fresh(args.out)
    fs, cfg, stages, anns = inputs(args)
    heldout, train_anns, val = heldout_rollouts(fs, anns, args)
    corpus = load_corpus(fs)
    seeds = [{"seed": s} for s in range(args.seeds)]
    preds, member_rows, ensembles, meta = {}, [], {}, {"heldout": heldout, "val": val}
    for arm in ARMS:
        acfg = override(cfg, arm_overrides(arm))
        spec = Sweep(
            name=f"binary-only-{arm}",
            description="The binary-only ablation, see experiments/exp_binary_only.py.",
            groups=(Group("seeds", members=tuple(seeds)),),
        )
        trained = run_sweep(
            spec, acfg, corpus, train_anns, stages.n_stages, out / f"sweep-{arm}",
            val_episodes=val, assets=run_assets(args, fs, stages), chunk=len(seeds),
        )  # fmt: skip
        run = load_run(out / f"sweep-{arm}" / "seeds" / "chunk-0")
        split = run.assets["split"]
        assert not (set(split["train"]) | set(split["val"])) & set(heldout)
        assert set(split["val"]) == set(val)
        assert (run.cfg.train.mc_weight, run.cfg.train.select_on) == (
            (1.0, "val_mse") if arm == "dual" else (0.0, "val_loss_bin")
        )
        store, st, truth = run_inputs(run)
        pred = with_split(predict(run, store, truth, st.n_stages), heldout, "heldout")
        preds[arm] = pred
        for t in trained:
            d = evaluate(members_subset(pred, [t["member"]]), n_boot=0, split="heldout").detection
            member_rows.append([
                arm, t["seed"], d.average_precision, d.auroc, d.detected_before_share,
                d.median_lead_s, t["val_loss_bin"], t["best_val_mse"], t["best_epoch"],
            ])  # fmt: skip
        ensembles[arm] = evaluate(pred, n_boot=args.n_boot, split="heldout")
    for arm in ARMS:
        meta[arm] = ensembles[arm].to_dict()
    held_eps = sorted(heldout)
    diff_ap = paired_difference(
        preds["dual"], preds["binary-only"], held_eps, M.average_precision, args.n_boot
    )
    diff_auc = paired_difference(
        preds["dual"], preds["binary-only"], held_eps, M.auroc, args.n_boot
    )
    by_seed = seed_tests(member_rows)
    meta.update(members=member_rows, diff_ap=diff_ap, diff_auroc=diff_auc, wall_s=str(clock),
                seed_tests_ap=by_seed)  # fmt: skip

    def ens_row(arm):
        d, ci = ensembles[arm].detection, ensembles[arm].ci
        iv = lambda x: f"[{x.low:.3f}, {x.high:.3f}]" if x and x.low is not None else ""  # noqa: E731
        return [
            arm, d.average_precision, iv(ci.average_precision), d.auroc, iv(ci.auroc),
            d.detected_before_share, d.median_lead_s, d.false_alarms_per_minute,
        ]  # fmt: skip

    def verdict(name, est, lo, hi):
        if not np.isfinite(lo):
            why = "--n-boot 0" if args.n_boot == 0 else "no resample where it is defined"
            return f"{name}: dual minus binary-only {est:+.3f} (no interval: {why})."
        sure = (
            "the interval excludes 0"
            if lo > 0 or hi < 0
            else "the interval includes 0: no difference detected at 95 % (which is not "
            "evidence that the arms are equal)"
        )
        return f"{name}: dual minus binary-only {est:+.3f} [{lo:+.3f}, {hi:+.3f}]; {sure}."

    n_success = sum(anns[e].outcome == "success" for e in heldout)
    ed = ensembles["dual"].detection
    body = [
        f"Store: `{args.store}` ({fs.n_episodes} episodes, {fs.n_rows} samples); encoder: "
        f"{fs.provenance()}.",
        f"Configuration `{cfg.name}` with `labels.vbin_route=intervals` in both arms, at most "
        f"{cfg.train.max_epochs} epochs, patience {cfg.train.patience}, {args.seeds} seeds per "
        f"arm; wall time {clock}.",
        f"Held-out rollout set: {len(heldout)} episodes ({n_success} successes, "
        f"{len(heldout) - n_success} failures; {ed.positive_frames} mistake frames of "
        f"{ed.frames} scored, {ed.onsets} mistake onsets), in neither training nor model "
        f"selection; validation (model selection): {len(val)} episodes.",
        "",
        "## Each arm's ensemble (the mean of its members' p_fail) on the held-out rollouts",
        "",
        *table(
            [
                "arm",
                "AP",
                "AP 95 % CI",
                "AUROC",
                "AUROC 95 % CI",
                "flagged before onset",
                "median lead (s)",
                "false alarms / min",
            ],
            [ens_row(arm) for arm in ARMS],
        ),
        "",
        "Paired bootstrap over the held-out episodes "
        f"({args.n_boot} resamples, the same episodes for both arms):",
        "",
        "- " + verdict("AP", *diff_ap),
        "- " + verdict("AUROC", *diff_auc),
        "",
        (
            f"Over the {len(by_seed['seeds'])} seeds, each member's AP, binary-only minus dual: "
            + ", ".join(f"{d:+.4f}" for d in by_seed["differences"])
            + f" (mean {by_seed['mean_difference']:+.4f}); paired t-test t = "
            f"{by_seed['paired_t']:.2f}, df {by_seed['paired_df']}, p = {by_seed['paired_p']:.3f}; "
            f"unpaired (Welch) p = {by_seed['welch_p']:.3f}."
            if "paired_p" in by_seed
            else "One seed per arm: no test over seeds."
        ),
        "",
        f"The intervals resample the held-out episodes with the {args.seeds} trained members "
        "of each arm fixed: they leave out how much another set of seeds would move the "
        "ensembles (the members' spread below shows that), and the two figures are two looks "
        "at the same predictions, not independent tests.",
        "",
        "## Every member",
        "",
        "The dual arm keeps each member's checkpoint of lowest V_mc validation MSE, the "
        "binary-only arm that of lowest V_bin validation BCE (the columns at the kept epoch; "
        "the binary-only arm's V_mc is untrained, its MSE says nothing).",
        "",
        *table(
            [
                "arm",
                "seed",
                "AP",
                "AUROC",
                "flagged before onset",
                "median lead (s)",
                "val BCE (V_bin)",
                "val MSE (V_mc)",
                "best epoch",
            ],
            member_rows,
        ),
        "",
        "The paper uses the segment labels in a binary-only ablation configuration and "
        "reports no figure for it, so there is no paper column.",
    ]
    for row in member_rows:
        print("  ".join(fmt(c) for c in row))
    cmd = "python experiments/exp_binary_only.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    path = write_report(out, "Binary-only ablation", cmd, body, meta)
    print(f"report: {path}")


if __name__ == "__main__":
    main()
