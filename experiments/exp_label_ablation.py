"""The labeling-scheme ablation (the paper's Table III) on a simulated-benchmark store.

The five failure shapes (MC-smooth, A outcome-scaled, B cliff, C-linear, C-late) train as one
vmapped program from the same initialisation (seed 0); every member keeps its checkpoint of
best validation MSE on its own target; all are then evaluated on the same held-out episodes
against the MC-smooth target, as the paper does. Writes OUT/report.md beside the paper's
numbers.

    python experiments/exp_label_ablation.py --store STORE --out OUT [--epochs 20]
"""

from __future__ import annotations

import sys

from vfjax.data import load_corpus
from vfjax.eval_run import evaluate_sweep
from vfjax.pipeline import (
    Clock,
    fmt,
    fresh,
    inputs,
    parser,
    run_assets,
    stratified_val,
    table,
    write_report,
)
from vfjax.sweep import run_sweep
from vfjax.sweeps import SWEEPS

# Table III (held-out rollouts; legacy four-view single-head recipe, ViT-L/16).
PAPER = {
    "mc-smooth": (0.00051, 0.024, 0.533, 0.390, 0.143),
    "outcome-scaled": (0.00192, 0.058, 0.504, 0.195, 0.309),
    "cliff": (0.00202, 0.047, 0.529, 0.275, 0.254),
    "c-linear": (0.00190, 0.058, 0.515, 0.266, 0.249),
    "c-late": (0.00178, 0.048, 0.516, 0.267, 0.250),
}


def main(argv=None):
    args = parser(__doc__).parse_args(argv)
    clock = Clock()
    out = fresh(args.out)
    fs, cfg, stages, anns = inputs(args)
    spec = SWEEPS["label-ablation"]
    val = stratified_val(fs, anns, args.val_fraction)
    trained = run_sweep(
        spec, cfg, load_corpus(fs), anns, stages.n_stages, out / "sweep", val_episodes=val,
        assets=run_assets(args, fs, stages),
    )  # fmt: skip
    rows, sweep_report = evaluate_sweep(out / "sweep", n_boot=0)
    by_shape = {r.shape: r for r in rows if not r.ensemble_of_run}
    own = {r["shape"]: r for r in trained}
    body_rows, paper_rows = [], []
    for shape, paper in PAPER.items():
        r, t = by_shape[shape], own[shape]
        body_rows.append([
            shape, t["best_val_mse"], t["val_loss_mc"], r.rollout_mae, r.mean_v_success,
            r.mean_v_fail, r.delta_v, t["best_epoch"],
        ])  # fmt: skip
        paper_rows.append([shape, *paper])
    body = [
        f"Store: `{args.store}` ({fs.n_episodes} episodes, {fs.n_rows} samples); encoder: "
        f"{fs.provenance()}.",
        f"Configuration `{cfg.name}` (d_model {cfg.model.d_model}, seq_len {cfg.model.seq_len}, "
        f"{cfg.model.n_views} views), at most {cfg.train.max_epochs} epochs, patience "
        f"{cfg.train.patience}; wall time {clock}.",
        "",
        "## Measured here",
        "",
        "Validation MSE and BCE are on each scheme's own target (the checkpoint criterion); "
        "the other columns are on the held-out (validation) rollouts against the MC-smooth "
        "target.",
        "",
        *table(
            [
                "scheme",
                "val MSE (own)",
                "val BCE (own)",
                "rollout MAE",
                "mean V succ",
                "mean V fail",
                "Delta V",
                "best epoch",
            ],
            body_rows,
        ),
        "",
        "## The paper (Table III)",
        "",
        *table(
            ["scheme", "val loss", "rollout MAE", "mean V succ", "mean V fail", "Delta V"],
            paper_rows,
        ),
        "",
        f"Per-member evaluation: `{sweep_report.relative_to(out)}`.",
    ]
    meta = {"measured": body_rows, "paper": PAPER, "wall_s": str(clock)}
    cmd = "python experiments/exp_label_ablation.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    path = write_report(out, "Label-shape ablation (Table III)", cmd, body, meta)
    print(f"report: {path}")
    for row in body_rows:
        print("  ".join(fmt(c) for c in row))


if __name__ == "__main__":
    main()
