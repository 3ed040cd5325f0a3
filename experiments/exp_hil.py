"""Manual annotations alone vs manual + takeover-derived labels (the paper's Table IV), under
the paper's protocol.

The paper's protocol (Section results:hil): the HIL episodes (rollouts with an operator's
takeovers; vf sim's `hil` source, else the episodes whose takeover flag is set anywhere) are
split into a held-out set (`--heldout-fraction`, the paper's 24 of 129) used only to measure
detection, and training episodes. Model selection (early stopping, the best checkpoint) uses a
validation set of manual episodes alone. "Manual only" trains on the manual episodes alone and
never sees a HIL episode; "manual + intervention" trains on the manual episodes plus the HIL
training episodes, whose only labels are their outcome and their takeover flag (an annotator's
intervals on them are removed: the flag is their only record of those mistakes), the takeover
segments added to the binary target (`labels.use_takeovers`) and the HIL episodes given a share
of the sampler's mass (`train.takeover_share_of=hil-episodes`, the paper's intervention share).
Every member is evaluated on the held-out HIL episodes against the paper's truth, derived from
the interventions alone (`paper_truth`: the held-out episodes' annotated intervals removed, the
binary target positive on `[t_s - labels.lead_s, t_e)` of each takeover, 1.5 s, and its run-up
`labels.ambiguous_s` masked, as the manual + intervention arm is trained), at a matched 5 %
per-frame false-positive rate; and, as a second named row, against the full truth the simulator
knows (every interval and every takeover, the protocol before 2026-12-25); manual-val MSE on
the manual validation set.

The grid (one program per window length and arm): manual-only x 2 seeds; manual + intervention
at intervention share {0.1, 0.2, 0.3} (beta 1, seed 0), at binary-head weight beta 0.5 (share
0.2), and at seed 1 (share 0.2, beta 1; with seed 0 the paper's deployed detector: a 2-seed
ensemble of seq_len 16, share 0.2), for each seq_len in --seq-lens.

    python experiments/exp_hil.py --store STORE --out OUT [--epochs 20] [--seq-lens 16 8]
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

from vfjax.config import override
from vfjax.data import load_corpus
from vfjax.eval_run import run_inputs
from vfjax.evaluate import detection_frames, evaluate, onset_episodes
from vfjax.metrics import bootstrap_ci
from vfjax.pipeline import (
    Clock,
    fresh,
    hil_episodes,
    inputs,
    parser,
    run_assets,
    stratified_val,
    table,
    with_split,
    write_report,
)
from vfjax.predict import members_subset, predict
from vfjax.rundir import load_run
from vfjax.sweep import run_sweep
from vfjax.sweeps import Group, Sweep

PAPER = {  # Table IV: manual only, manual + intervention single, ensemble
    "average_precision": (0.38, 0.79, 0.82),
    "auroc": (0.69, 0.93, 0.94),
    "detected_before_takeover_share": (0.35, 0.95, 0.95),
    "median_takeover_lead_s": (1.2, 2.4, 2.4),
    "manual_val_mse": (1e-3, 1e-3, 1e-3),
}


def without_hil_intervals(annotations: dict, hil: set[int]) -> dict:
    """The annotations a manual annotator would have made without the takeover data: the HIL
    episodes' mistake intervals (and their severities) removed, their outcome kept; the
    takeover flag is then their only record of those mistakes."""
    return {
        e: dataclasses.replace(a, intervals=()) if e in hil else a for e, a in annotations.items()
    }


MANUAL_MEMBERS = tuple({"use_takeovers": False, "seed": s} for s in (0, 1))
HIL_MEMBERS = (
    *(
        {"use_takeovers": True, "takeover_share": x, "beta": 1.0, "seed": 0}
        for x in (0.1, 0.2, 0.3)
    ),
    {"use_takeovers": True, "takeover_share": 0.2, "beta": 0.5, "seed": 0},
    {"use_takeovers": True, "takeover_share": 0.2, "beta": 1.0, "seed": 1},
)
DEPLOYED = (1, 4)  # of HIL_MEMBERS: share 0.2, beta 1, seeds 0 and 1

# The paper's 54-run sweep (Table IV's caption, Figure hil_sweep): label shape x intervention
# share x context length x detection-head weight, 48 manual + intervention runs and 6
# manual-only ones. The paper does not list the levels; these are ours: shapes {MC-smooth,
# C-late}, shares {0.1, 0.2, 0.3, 0.5}, seq_len {8, 16} (--seq-lens), beta {0.5, 1, 2}; the
# manual-only runs at each beta (shape and share do not apply to them: MC-smooth). One more
# member, seed 1 of share 0.2 and beta 1, makes the deployed 2-seed ensemble; it is not in the
# strip figure's 48.
PAPER_MANUAL = tuple({"use_takeovers": False, "beta": b, "seed": 0} for b in (0.5, 1.0, 2.0))
PAPER_HIL = (
    *(
        {"use_takeovers": True, "shape": shape, "takeover_share": x, "beta": b, "seed": 0}
        for shape in ("mc-smooth", "c-late")
        for x in (0.1, 0.2, 0.3, 0.5)
        for b in (0.5, 1.0, 2.0)
    ),
    {"use_takeovers": True, "shape": "mc-smooth", "takeover_share": 0.2, "beta": 1.0, "seed": 1},
)
PAPER_DEPLOYED = (4, 24)  # of PAPER_HIL: mc-smooth, share 0.2, beta 1, seeds 0 and 1
GRIDS = {
    "small": (MANUAL_MEMBERS, HIL_MEMBERS, DEPLOYED),
    "paper": (PAPER_MANUAL, PAPER_HIL, PAPER_DEPLOYED),
}
PAPER_HELDOUT = 24 / 129  # the paper's held-out share of its HIL episodes


def paper_truth(run, manual: dict):
    """(the run with its labels as the paper's held-out truth is derived, those annotations):
    the takeover segments in the binary target (`labels.use_takeovers`, positives from
    `lead_s` before each takeover to its end, the run-up masked) and the HIL episodes'
    annotated intervals removed (`manual`), whatever the arm trained on. Only the labels the
    predictions are scored against change; the model and its inputs are the run's."""
    cfg = override(run.cfg, ["labels.use_takeovers=true"])
    return dataclasses.replace(run, cfg=cfg), manual


def protocol(manual: dict, hil: set[int], val: list[int], heldout_fraction: float, seed: int = 0):
    """The paper's protocol over the annotated episodes `manual` (episode -> annotation, the HIL
    episodes' intervals already removed): (held-out HIL episodes, the manual-only arm's
    annotations, the manual + intervention arm's annotations). The held-out episodes are
    `heldout_fraction` of the HIL episodes (at least one, seeded), in neither arm; the
    manual-only arm has no HIL episode at all; `val` (manual episodes) selects the models."""
    import numpy as np

    hil_ids = sorted(e for e in hil if e in manual)
    if len(hil_ids) < 2:
        raise SystemExit(f"the store has {len(hil_ids)} annotated HIL episodes; need at least 2")
    bad = sorted(set(val) & set(hil_ids))
    if bad:
        raise SystemExit(f"validation episodes {bad} are HIL episodes; model selection is manual")
    k = min(len(hil_ids) - 1, max(1, round(heldout_fraction * len(hil_ids))))
    heldout = sorted(int(e) for e in np.random.default_rng(seed).permutation(hil_ids)[:k])
    manual_arm = {e: a for e, a in manual.items() if e not in hil}
    hil_arm = {e: a for e, a in manual.items() if e not in set(heldout)}
    return heldout, manual_arm, hil_arm


def _finite(x, default: float) -> float:
    return float(x) if x is not None and math.isfinite(x) else default


def figures(out: Path, detail: list, curves: dict, n0: int, manual: int) -> list[str]:
    """The paper's two Table IV figures: every member's held-out AP, manual-only (gray) against
    manual + intervention (blue) (its Figure hil_sweep), and the PR and ROC curves of the
    deployed ensemble against the manual-only member `manual` (chosen on manual-val MSE) at the
    first window length (its Figure hil_prroc). Returns the report's lines."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from vfjax.metrics import average_precision, roc_curve
    from vfjax.report import pr_curve

    rng = np.random.default_rng(0)
    fig, ax = plt.subplots(figsize=(4.5, 3.5))
    for x, (kind, color) in enumerate((("manual only", "0.5"), ("manual + intervention", "C0"))):
        ap = [r[6] for r in detail if r[1] == kind and r[6] is not None and math.isfinite(r[6])]
        ax.scatter(x + rng.uniform(-0.15, 0.15, len(ap)), ap, s=14, color=color, alpha=0.8)
    ax.set_xticks(
        [0, 1],
        [
            f"manual only ({sum(r[1] == 'manual only' for r in detail)})",
            f"+ intervention ({sum(r[1] != 'manual only' for r in detail)})",
        ],
    )
    ax.set_ylabel("held-out average precision")
    fig.tight_layout()
    fig.savefig(out / "hil_sweep.png", dpi=120)
    plt.close(fig)

    best = ("manual", manual)
    fig, (pr, roc) = plt.subplots(1, 2, figsize=(8, 3.5))
    for key, label, color in (
        (best, "manual only", "0.5"),
        (("hil", "ensemble"), "+ intervention (ensemble)", "C0"),
    ):
        score, pos = curves[key]
        fpr, tpr, _ = roc_curve(score, pos)
        recall, precision = pr_curve(score, pos)
        ap = average_precision(score, pos)
        pr.plot(recall, precision, color=color, label=f"{label}, AP {ap:.3f}")
        roc.plot(fpr, tpr, color=color, label=label)
    pr.set(xlabel="recall", ylabel="precision", title=f"held-out frames, seq_len {n0}")
    roc.set(xlabel="false-positive rate", ylabel="true-positive rate")
    roc.plot([0, 1], [0, 1], ":", color="0.7")
    pr.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "hil_prroc.png", dpi=120)
    plt.close(fig)
    return [
        "## Figures", "",
        "Every member's held-out AP, manual only (gray) and manual + intervention (blue):", "",
        "![every member](hil_sweep.png)", "",
        f"PR and ROC on the held-out frames (seq_len {n0}): the deployed ensemble against the "
        "manual-only member of lowest manual-val MSE:", "", "![PR and ROC](hil_prroc.png)", "",
    ]  # fmt: skip


def summarise_onset_episodes(per_onset, n_boot: int, seed: int = 0) -> dict:
    """The per-onset-episode figures with percentile bootstrap intervals over the episodes:
    the share flagged before the onset, the share flagged within the window at all, and the
    median lead of the flagged ones (NaN when none is)."""

    def before(sample):
        return float(np.mean([o.before for o in sample])) if sample else math.nan

    def flagged(sample):
        return float(np.mean([np.isfinite(o.lead_s) for o in sample])) if sample else math.nan

    def median_lead(sample):
        leads = [o.lead_s for o in sample if np.isfinite(o.lead_s)]
        return float(np.median(leads)) if leads else math.nan

    out = {"episodes": len(per_onset), "n_boot": n_boot}
    for name, f in (("before_share", before), ("flagged_share", flagged),
                    ("median_lead_s", median_lead)):  # fmt: skip
        est, lo, hi = bootstrap_ci(per_onset, f, n_boot=n_boot, seed=seed) if per_onset else (
            math.nan, math.nan, math.nan)  # fmt: skip
        out[name] = {"estimate": est, "low": lo, "high": hi}
    return out


def onset_table(summary: dict) -> list[str]:
    def cell(d, spec):
        est, lo, hi = d["estimate"], d["low"], d["high"]
        if not np.isfinite(est):
            return "n/a"
        ci = f" [{lo:{spec}}, {hi:{spec}}]" if np.isfinite(lo) else ""
        return f"{est:{spec}}{ci}"

    return table(
        ["onset episodes", "flagged before the onset", "flagged within the window",
         "median lead of the flagged (s)"],
        [[summary["episodes"], cell(summary["before_share"], ".2f"),
          cell(summary["flagged_share"], ".2f"), cell(summary["median_lead_s"], ".2f")]],
    )  # fmt: skip


def main(argv=None):
    p = parser(__doc__, default_config="sim-aloha")
    p.add_argument(
        "--seq-lens",
        nargs="+",
        type=int,
        default=None,
        help="window lengths (default: 16; with --grid paper: 16 8)",
    )
    p.add_argument(
        "--grid", default="small", choices=sorted(GRIDS),
        help="small: 2 manual-only + 5 manual + intervention members per window length; "
        "paper: the paper's 54-run sweep (6 + 48, and the ensemble's second seed)",
    )  # fmt: skip
    p.add_argument(
        "--heldout-fraction", type=float, default=PAPER_HELDOUT,
        help="share of the HIL episodes held out for detection only (the paper: 24 of 129)",
    )  # fmt: skip
    p.add_argument(
        "--share-of", default="hil-episodes", choices=("hil-episodes", "takeover-frames"),
        help="train.takeover_share_of of the manual + intervention arm (the paper's reading: "
        "the HIL episodes' share of the sampler's mass)",
    )  # fmt: skip
    p.add_argument(
        "--resume", action="store_true",
        help="keep --out and go on: a finished run is read back as it is, a killed one "
        "continues from its last checkpoint (the same settings; see vf train --resume)",
    )  # fmt: skip
    args = p.parse_args(argv)
    if args.seq_lens is None:
        args.seq_lens = [16, 8] if args.grid == "paper" else [16]
    manual_members, hil_members, deployed = GRIDS[args.grid]
    clock = Clock()
    out = args.out if args.resume and args.out.exists() else fresh(args.out)
    fs, cfg, stages, full = inputs(args)  # the full truth: every interval, every takeover
    cfg = override(cfg, [f"train.takeover_share_of={args.share_of}"])
    if cfg.labels.vbin_route != "intervals":
        raise SystemExit("this experiment needs labels.vbin_route=intervals (mistake segments)")
    sources = fs.meta["sources"]
    full_dirs = args.annotations or [Path(s["root"]) / "annotations" for s in sources]
    corpus = load_corpus(fs)
    hil = hil_episodes(fs, corpus, full)
    manual = without_hil_intervals(full, hil)
    manual_eps = {e: a for e, a in manual.items() if e not in hil}
    val = stratified_val(fs, manual_eps, args.val_fraction)
    heldout, manual_arm, hil_arm = protocol(manual, hil, val, args.heldout_fraction)
    assets = run_assets(args, fs, stages, annotations=full_dirs)
    arms = {"manual": (manual_members, manual_arm), "hil": (hil_members, hil_arm)}
    for arm, (members, anns) in arms.items():
        spec = Sweep(
            name=f"hil-{arm}",
            description="Manual vs manual + intervention (Table IV), see experiments/exp_hil.py.",
            groups=tuple(
                Group(f"seq_len-{n}", overrides=(f"model.seq_len={n}",), members=members)
                for n in args.seq_lens
            ),
        )
        run_sweep(
            spec, cfg, corpus, anns, stages.n_stages, out / f"sweep-{arm}", val_episodes=val,
            assets=assets, chunk=len(members),  # one run per group: members index its slots
            resume=args.resume,
        )  # fmt: skip

    detail, grid, headline, held, curves, ens_pred = [], [], {}, {}, {}, {}
    full_headline = {}
    for n in args.seq_lens:
        for arm, (members, _) in arms.items():
            run = load_run(out / f"sweep-{arm}" / f"seq_len-{n}" / "chunk-0")
            trained = set(run.assets["split"]["train"]) | set(run.assets["split"]["val"])
            # The protocol, checked on what the run recorded: no held-out episode trained or
            # selected a model, and the manual-only arm saw no HIL episode.
            assert not trained & set(heldout), f"{run.run_dir}: a held-out episode trained"
            assert arm != "manual" or not trained & hil, f"{run.run_dir}: a HIL episode trained"
            assert set(run.assets["split"]["val"]) == set(val)
            store, st, anns = run_inputs(run)  # the full truth: every interval and takeover
            full_pred = with_split(predict(run, store, anns, st.n_stages), heldout, "heldout")
            truth_run, truth_anns = paper_truth(run, manual)
            pred = with_split(
                predict(truth_run, store, truth_anns, st.n_stages), heldout, "heldout"
            )
            for i, m in enumerate(members):
                one = members_subset(pred, [i])
                full = evaluate(members_subset(full_pred, [i]), n_boot=0, split="heldout")
                # The paper grid's last member only completes the deployed ensemble.
                grid.append(not (args.grid == "paper" and arm == "hil" and i == len(members) - 1))
                od = evaluate(one, n_boot=0, split="heldout").detection
                kind = "manual + intervention" if m["use_takeovers"] else "manual only"
                if n == args.seq_lens[0]:
                    curves[(arm, i)] = detection_frames(one, "heldout")
                detail.append([
                    n, kind, m.get("shape", cfg.labels.shape), m.get("takeover_share", "-"),
                    m.get("beta", cfg.train.beta), m["seed"],
                    od.average_precision, od.auroc, od.detected_before_takeover_share,
                    od.median_takeover_lead_s, evaluate(one, n_boot=0, split="val").value.mse,
                    od.paper_detected_before_takeover_share, od.paper_median_takeover_lead_s,
                    full.detection.average_precision, full.detection.auroc,
                ])  # fmt: skip
            if arm == "hil":
                ens = members_subset(pred, deployed)
                if n == args.seq_lens[0]:
                    curves[("hil", "ensemble")] = detection_frames(ens, "heldout")
                headline[n] = evaluate(ens, n_boot=args.n_boot, split="heldout")
                full_headline[n] = evaluate(
                    members_subset(full_pred, deployed), n_boot=0, split="heldout"
                )
                ens_pred[n] = ens
                held[n] = evaluate(ens, n_boot=0, split="val").value.mse
    n0 = args.seq_lens[0]  # the side-by-side table is for the first window length
    # Table IV's single models, chosen without the held-out set: the manual-only member of
    # lowest manual-val MSE (the paper selects on the manual set), and the deployed
    # configuration's seed-0 member (share 0.2, beta 1, fixed before any result).
    manual_rows = [r for r in detail if r[1] == "manual only" and r[0] == n0]
    hil_rows = [r for r in detail if r[1] != "manual only" and r[0] == n0]
    best_manual = min(manual_rows, key=lambda r: _finite(r[10], math.inf))
    best_hil = hil_rows[deployed[0]]
    in_grid = [r for r, g in zip(detail, grid, strict=True) if g]
    all_manual = [_finite(r[6], -math.inf) for r in in_grid if r[1] == "manual only"]
    all_hil = [_finite(r[6], math.inf) for r in in_grid if r[1] != "manual only"]
    e = headline[n0]
    ed, ci = e.detection, e.ci
    n_hil_train = len(set(hil_arm) & hil)
    per_onset = onset_episodes(
        ens_pred[n0], split="heldout", threshold=ed.threshold, sustain=ed.sustain_samples,
        window_s=ed.window_s,
    )  # fmt: skip
    onset_summary = summarise_onset_episodes(per_onset, args.n_boot)
    body = [
        f"Store: `{args.store}` ({fs.n_episodes} episodes); encoder: {fs.provenance()}.",
        f"Configuration `{cfg.name}` (`train.takeover_share_of={args.share_of}`), at most "
        f"{cfg.train.max_epochs} epochs; wall time {clock}.",
        f"Protocol (the paper's): {len(hil)} HIL episodes, {len(heldout)} held out for "
        f"detection only ({ed.takeovers} takeovers, {ed.onsets} mistake onsets there), "
        f"{n_hil_train} in the manual + intervention arm's training; {len(manual_eps)} manual "
        f"episodes, {len(val)} of them the validation set that selects every model; the "
        f"manual-only arm trains on {len(manual_arm) - len(val)} manual episodes and no HIL "
        "episode.",
        f"Held-out HIL episodes: {heldout}.",
        "",
        "## Every member (detection on the held-out HIL episodes, val MSE on the manual "
        "validation set)",
        "",
        *table(
            ["seq_len", "labels", "label shape", "intervention share", "beta", "seed", "AP",
             "AUROC",
             "before takeover", "median lead (s)", "val MSE",
             "before takeover (paper's count)", "median lead (paper's, s)",
             "AP (full truth)", "AUROC (full truth)"],
            detail,
        ),
        "",
        "Detection is scored against the paper's held-out truth, derived from the interventions "
        f"alone (positives from {cfg.labels.lead_s:g} s before each takeover to its end, the "
        f"{cfg.labels.ambiguous_s:g} s run-up masked); the last two columns score the same "
        "predictions against the full truth the simulator knows (every interval and takeover).",
        "",
        f"Over the grid ({len(all_manual)} manual-only, {len(all_hil)} manual + intervention "
        f"members): best manual-only AP {max(all_manual):.3f}; manual + intervention AP from "
        f"{min(all_hil):.3f} to {max(all_hil):.3f}: "
        + ("every manual + intervention member beats every manual-only one."
           if min(all_hil) > max(all_manual) else
           "the two clusters overlap (the paper found a clean gap)."),
        "",
        f"## Table IV, side by side (seq_len {n0})",
        "",
        *table(
            ["metric", "manual only (lowest manual-val MSE)",
             "+ intervention (single: share 0.2, beta 1, seed 0)",
             "+ intervention (2-seed ensemble, share 0.2)", "paper: manual", "paper: single",
             "paper: ensemble"],
            [
                ["average precision", best_manual[6], best_hil[6], ed.average_precision,
                 *PAPER["average_precision"]],
                ["AUROC", best_manual[7], best_hil[7], ed.auroc, *PAPER["auroc"]],
                ["average precision, full truth (not the paper's)", best_manual[13],
                 best_hil[13], full_headline[n0].detection.average_precision, "", "", ""],
                ["AUROC, full truth (not the paper's)", best_manual[14], best_hil[14],
                 full_headline[n0].detection.auroc, "", "", ""],
                ["detected before takeover (the paper's count)", best_manual[11], best_hil[11],
                 ed.paper_detected_before_takeover_share,
                 *PAPER["detected_before_takeover_share"]],
                ["median lead over detected takeovers (s)", best_manual[12], best_hil[12],
                 ed.paper_median_takeover_lead_s, *PAPER["median_takeover_lead_s"]],
                ["detected before takeover (the project's count)", best_manual[8],
                 best_hil[8], ed.detected_before_takeover_share, "", "", ""],
                ["median lead, every matched alert (s)", best_manual[9], best_hil[9],
                 ed.median_takeover_lead_s, "", "", ""],
                ["manual-val MSE", best_manual[10], best_hil[10], held[n0],
                 *PAPER["manual_val_mse"]],
            ],
        ),
        "",
        f"Ensemble 95 % bootstrap intervals over the held-out episodes: AP "
        f"[{ci.average_precision.low:.3f}, {ci.average_precision.high:.3f}], "
        f"AUROC [{ci.auroc.low:.3f}, {ci.auroc.high:.3f}]." if ci.auroc else "",
        "",
        "## Per onset episode (the deployed ensemble)",
        "",
        "Each held-out episode with a mistake counted once, at its first onset (the paper's "
        "\"one of twenty onset episodes\"): the first sustained alert that began within "
        f"{ed.window_s:g} s of it, at the ensemble's matched {ed.fpr_target:.0%} FPR threshold; "
        "95 % bootstrap intervals over these episodes.",
        "",
        *onset_table(onset_summary),
        "",
        *figures(out, in_grid, curves, n0, manual_rows.index(best_manual)),
    ]  # fmt: skip
    meta = {
        "detail": detail, "paper": PAPER, "heldout": heldout, "val": val,
        "hil": sorted(hil), "share_of": args.share_of,
        "ensemble": {str(k): v.to_dict() for k, v in headline.items()},
        "truth": "paper: intervention-derived (labels.use_takeovers, HIL intervals removed)",
        "ensemble_full_truth": {str(k): v.to_dict() for k, v in full_headline.items()},
        "onset_episodes": [dataclasses.asdict(o) for o in per_onset],
        "onset_summary": onset_summary,
    }  # fmt: skip
    cmd = "python experiments/exp_hil.py " + " ".join(sys.argv[1:] if argv is None else argv)
    path = write_report(out, "Manual vs manual + intervention (Table IV)", cmd, body, meta)
    print(f"report: {path}")


if __name__ == "__main__":
    main()
