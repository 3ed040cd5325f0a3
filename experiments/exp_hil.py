"""Manual annotations alone vs manual + takeover-derived labels (the paper's Table IV).

"Manual" is what an annotator would have labelled without the takeover data: the annotation
tables with the human-in-the-loop episodes' mistake intervals removed (their takeovers are the
only record of those mistakes). "Manual + intervention" adds the takeover segments to the binary
target (`labels.use_takeovers`), with the takeovers capped at a share of the sampler's mass.
Every member is evaluated on the same held-out episodes against the same full truth (every
interval and every takeover), at a matched 5 % per-frame false-positive rate.

The grid (one program per window length): manual-only x 2 seeds, and manual + intervention at
takeover share {0.1, 0.2, 0.3} (beta 1, seed 0), at binary-head weight beta 0.5 (share 0.2),
and at seed 1 (share 0.2, beta 1; with seed 0 the paper's deployed detector: a 2-seed ensemble
of seq_len 16, share 0.2), for each seq_len in --seq-lens.

    python experiments/exp_hil.py --store STORE --out OUT [--epochs 20] [--seq-lens 16 8]
"""

from __future__ import annotations

import csv
import shutil
import sys
from pathlib import Path

from vfjax.data import load_corpus, store_annotations
from vfjax.eval_run import evaluate_sweep, run_inputs
from vfjax.evaluate import evaluate
from vfjax.pipeline import (
    Clock,
    fresh,
    inputs,
    parser,
    run_assets,
    stratified_val,
    table,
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


def manual_only(src: Path, dst: Path) -> Path:
    """A copy of an annotation directory without the hil episodes' interval and severity rows."""
    dst.mkdir(parents=True, exist_ok=True)
    for f in src.iterdir():
        if f.is_file():
            shutil.copy(f, dst / f.name)
    episodes = src / "episodes.csv"
    if not episodes.is_file():
        raise SystemExit(f"{episodes}: need the episode table of vf sim to know the hil episodes")
    with episodes.open() as f:
        hil = {row["episode"] for row in csv.DictReader(f) if row["source"] == "hil"}
    for name in ("intervals.csv", "severity.csv"):
        if (src / name).is_file():
            with (src / name).open() as f:
                reader = csv.DictReader(f)
                kept = [r for r in reader if r["episode"] not in hil]
                fields = reader.fieldnames
            with (dst / name).open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=fields, lineterminator="\n")
                w.writeheader()
                w.writerows(kept)
    return dst


MEMBERS = (
    tuple({"use_takeovers": False, "seed": s} for s in (0, 1))
    + tuple(
        {"use_takeovers": True, "takeover_share": share, "beta": 1.0, "seed": 0}
        for share in (0.1, 0.2, 0.3)
    )
    + ({"use_takeovers": True, "takeover_share": 0.2, "beta": 0.5, "seed": 0},)
    + ({"use_takeovers": True, "takeover_share": 0.2, "beta": 1.0, "seed": 1},)
)
DEPLOYED = (3, 6)  # share 0.2, beta 1, seeds 0 and 1


def main(argv=None):
    p = parser(__doc__, default_config="sim-aloha")
    p.add_argument("--seq-lens", nargs="+", type=int, default=[16])
    args = p.parse_args(argv)
    clock = Clock()
    out = fresh(args.out)
    fs, cfg, stages, _ = inputs(args)
    if cfg.labels.vbin_route != "intervals":
        raise SystemExit("this experiment needs labels.vbin_route=intervals (mistake segments)")
    sources = fs.meta["sources"]
    full_dirs = args.annotations or [Path(s["root"]) / "annotations" for s in sources]
    manual_dirs = [
        manual_only(Path(d), out / f"manual-annotations-{i}") for i, d in enumerate(full_dirs)
    ]
    manual, _ = store_annotations(fs, stages, manual_dirs)
    spec = Sweep(
        name="hil",
        description="Manual vs manual + intervention (Table IV), see experiments/exp_hil.py.",
        groups=tuple(
            Group(f"seq_len-{n}", overrides=(f"model.seq_len={n}",), members=MEMBERS)
            for n in args.seq_lens
        ),
    )
    val = stratified_val(fs, manual, args.val_fraction)
    run_sweep(
        spec, cfg, load_corpus(fs), manual, stages.n_stages, out / "sweep", val_episodes=val,
        assets=run_assets(args, fs, stages, annotations=full_dirs),
    )  # fmt: skip
    # Evaluation against the full truth (the assets name the full annotation directories).
    _, sweep_report = evaluate_sweep(out / "sweep", n_boot=0)

    detail, headline = [], {}
    for n in args.seq_lens:
        run = load_run(out / "sweep" / f"seq_len-{n}" / "chunk-0")
        store, st, anns = run_inputs(run)
        pred = predict(run, store, anns, st.n_stages)
        # Manual-val MSE: the smooth head on the manually annotated validation episodes.
        for i, m in enumerate(MEMBERS):
            one = evaluate(members_subset(pred, [i]), n_boot=0)
            kind = "manual + intervention" if m["use_takeovers"] else "manual only"
            od = one.detection
            detail.append([
                n, kind, m.get("takeover_share", "-"), m.get("beta", 1.0), m["seed"],
                od.average_precision, od.auroc, od.detected_before_takeover_share,
                od.median_takeover_lead_s, one.value.mse,
                od.paper_detected_before_takeover_share, od.paper_median_takeover_lead_s,
            ])  # fmt: skip
        ens = evaluate(members_subset(pred, DEPLOYED), n_boot=args.n_boot)
        headline[n] = ens
    n0 = args.seq_lens[0]  # the side-by-side table is for the first window length
    manual_rows = [r for r in detail if r[1] == "manual only" and r[0] == n0]
    hil_rows = [r for r in detail if r[1] != "manual only" and r[0] == n0]
    best_manual = max(manual_rows, key=lambda r: r[5] or 0)
    best_hil = max(hil_rows, key=lambda r: r[5] or 0)
    worst_hil = min(hil_rows, key=lambda r: r[5] or 0)
    e = headline[n0]
    ed, ci = e.detection, e.ci
    body = [
        f"Store: `{args.store}` ({fs.n_episodes} episodes); encoder: {fs.provenance()}.",
        f"Configuration `{cfg.name}`, at most {cfg.train.max_epochs} epochs; wall time {clock}.",
        f"Held-out set: {e.episodes.evaluated} validation episodes, "
        f"{ed.takeovers} takeovers, {ed.onsets} mistake onsets.",
        "",
        "## Every member",
        "",
        *table(
            ["seq_len", "labels", "takeover share", "beta", "seed", "AP", "AUROC",
             "before takeover", "median lead (s)", "val MSE",
             "before takeover (paper's count)", "median lead (paper's, s)"],
            detail,
        ),
        "",
        f"Best manual-only AP {best_manual[5]:.3f}; manual + intervention AP from "
        f"{worst_hil[5]:.3f} to {best_hil[5]:.3f}: "
        + ("every manual + intervention member beats every manual-only one."
           if worst_hil[5] > best_manual[5] else
           "the two clusters overlap (the paper found a clean gap)."),
        "",
        f"## Table IV, side by side (seq_len {n0})",
        "",
        *table(
            ["metric", "manual only (best)", "+ intervention (best single)",
             "+ intervention (2-seed ensemble, share 0.2)", "paper: manual", "paper: single",
             "paper: ensemble"],
            [
                ["average precision", best_manual[5], best_hil[5], ed.average_precision,
                 *PAPER["average_precision"]],
                ["AUROC", best_manual[6], best_hil[6], ed.auroc, *PAPER["auroc"]],
                ["detected before takeover (the paper's count)", best_manual[10], best_hil[10],
                 ed.paper_detected_before_takeover_share,
                 *PAPER["detected_before_takeover_share"]],
                ["median lead over detected takeovers (s)", best_manual[11], best_hil[11],
                 ed.paper_median_takeover_lead_s, *PAPER["median_takeover_lead_s"]],
                ["detected before takeover (the project's count)", best_manual[7],
                 best_hil[7], ed.detected_before_takeover_share, "", "", ""],
                ["median lead, every matched alert (s)", best_manual[8], best_hil[8],
                 ed.median_takeover_lead_s, "", "", ""],
                ["val MSE", best_manual[9], best_hil[9], e.value.mse,
                 *PAPER["manual_val_mse"]],
            ],
        ),
        "",
        f"Ensemble 95 % bootstrap intervals over episodes: AP "
        f"[{ci.average_precision.low:.3f}, {ci.average_precision.high:.3f}], "
        f"AUROC [{ci.auroc.low:.3f}, {ci.auroc.high:.3f}]." if ci.auroc else "",
        "",
        f"Per-member evaluation with the sweep scatter: `{sweep_report.relative_to(out)}`.",
    ]  # fmt: skip
    meta = {
        "detail": detail, "paper": PAPER,
        "ensemble": {str(k): v.to_dict() for k, v in headline.items()},
    }  # fmt: skip
    cmd = "python experiments/exp_hil.py " + " ".join(sys.argv[1:] if argv is None else argv)
    path = write_report(out, "Manual vs manual + intervention (Table IV)", cmd, body, meta)
    print(f"report: {path}")


if __name__ == "__main__":
    main()
