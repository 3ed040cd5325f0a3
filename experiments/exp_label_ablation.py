"""The labeling-scheme ablation (the paper's Table III) on a simulated-benchmark store.

The five failure shapes (MC-smooth, A outcome-scaled, B cliff, C-linear, C-late) train as one
vmapped program from the same initialisation (seed 0); every member keeps its checkpoint of
best validation MSE on the MC-smooth target (`train.select_on=val_mse_mc_smooth`: the paper keeps
"the checkpoint with the best validation MSE on the original target", which we read as the
MC-smooth label the other four shapes are alternatives to; before 2026-12-25 each member kept
its checkpoint by the MSE on its own target); all are then evaluated against the MC-smooth
target on a held-out rollout set that neither trains nor selects a model (the paper's 12
successes and 9 failures; here `--heldout-fraction` of each rollout kind), as the paper does.

Two recipes (`--recipe`, default both):
- `paper`: the paper's legacy single-head recipe (the `paper-label-ablation` configuration's
  label and training settings): the second head learns the episode's success / failure flag at
  every frame (`labels.bin_target=episode`) as a regulariser at beta 0.1, a 32-sample window.
  The paper also used four views (3 cameras + the cam_high ROI); the store's views are used
  here (a four-view store: `vf extract --views` with those four).
- `dual`: the dual head (the per-frame `V_bin` at beta 1), with the legacy recipe's labels and
  window (the single point, no takeovers, 32 samples), so that the recipe (the second head's
  target and its weight) is the one variable between the two.

The paper's Table III data had no human-in-the-loop episodes: the HIL episodes (vf sim's `hil`
source, or a takeover flag anywhere; `vfjax.pipeline.hil_episodes`) are left out of training,
validation and the held-out set (`--include-hil` keeps them, as the runs before 2026-12-25 did).

Writes OUT/report.md beside the paper's numbers.

    python experiments/exp_label_ablation.py --store STORE --out OUT [--epochs 20] [--recipe both]
"""

from __future__ import annotations

import sys

from vfjax.config import get_config, override
from vfjax.data import load_corpus
from vfjax.eval_run import run_inputs
from vfjax.evaluate import evaluate
from vfjax.pipeline import (
    Clock,
    add_heldout_fraction,
    fmt,
    fresh,
    heldout_rollouts,
    hil_episodes,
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
from vfjax.sweeps import SWEEPS

# Table III (held-out rollouts; legacy four-view single-head recipe, ViT-L/16).
PAPER = {
    "mc-smooth": (0.00051, 0.024, 0.533, 0.390, 0.143),
    "outcome-scaled": (0.00192, 0.058, 0.504, 0.195, 0.309),
    "cliff": (0.00202, 0.047, 0.529, 0.275, 0.254),
    "c-linear": (0.00190, 0.058, 0.515, 0.266, 0.249),
    "c-late": (0.00178, 0.048, 0.516, 0.267, 0.250),
}


def recipe_overrides(recipe: str) -> list[str]:
    """The settings a recipe puts over the experiment's configuration: the paper's legacy
    recipe is `paper-label-ablation`'s labels (the episode-level target, the single point, no
    takeovers: nothing but the label shape and the outcome), beta and window; the dual head
    changes nothing."""
    select = ["train.select_on=val_mse_mc_smooth"]  # both: the paper's "original target"
    legacy = get_config("paper-label-ablation")
    if recipe == "dual":  # the legacy labels and window: only the second head's recipe differs
        return [
            f"labels.vbin_route={legacy.labels.vbin_route}",
            f"labels.use_takeovers={str(legacy.labels.use_takeovers).lower()}",
            f"model.seq_len={legacy.model.seq_len}",
            *select,
        ]
    return [
        f"labels.bin_target={legacy.labels.bin_target}",
        f"labels.vbin_route={legacy.labels.vbin_route}",
        f"labels.use_takeovers={str(legacy.labels.use_takeovers).lower()}",
        f"train.beta={legacy.train.beta}",
        f"model.seq_len={legacy.model.seq_len}",
        *select,
    ]


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--recipe", default="both", choices=("both", "paper", "dual"))
    add_heldout_fraction(p, "the rollout metrics")
    p.add_argument(
        "--include-hil",
        action="store_true",
        help="keep the human-in-the-loop episodes (the paper's Table III data had none)",
    )
    args = p.parse_args(argv)
    clock = Clock()
    out = fresh(args.out)
    fs, cfg, stages, anns = inputs(args)
    corpus = load_corpus(fs)
    hil = set() if args.include_hil else hil_episodes(fs, corpus, anns)
    anns = {e: a for e, a in anns.items() if e not in hil}
    heldout, train_anns, val = heldout_rollouts(fs, anns, args)
    spec = SWEEPS["label-ablation"]
    recipes = ["paper", "dual"] if args.recipe == "both" else [args.recipe]
    n_success = sum(anns[e].outcome == "success" for e in heldout)
    body = []
    meta = {"paper": PAPER, "heldout": heldout, "val": val, "hil_left_out": sorted(hil),
            "recipes": {}}  # fmt: skip
    for recipe in recipes:
        rcfg = override(cfg, recipe_overrides(recipe))
        sweep_dir = out / f"sweep-{recipe}"
        trained = run_sweep(
            spec, rcfg, corpus, train_anns, stages.n_stages, sweep_dir, val_episodes=val,
            assets=run_assets(args, fs, stages),
        )  # fmt: skip
        run = load_run(sweep_dir / spec.groups[0].name / "chunk-0")
        split = run.assets["split"]
        assert not (set(split["train"]) | set(split["val"])) & set(heldout)
        store, st, truth = run_inputs(run)
        pred = with_split(predict(run, store, truth, st.n_stages), heldout, "heldout")
        own = {r["shape"]: r for r in trained}
        rows = []
        for shape in PAPER:
            t = own[shape]
            v = evaluate(members_subset(pred, [t["member"]]), n_boot=0, split="heldout").value
            rows.append([
                shape, t["best_val_mse"], t["val_loss_mc"], v.mae, v.mean_v_success,
                v.mean_v_fail, v.delta_v, t["best_epoch"], t["best_score"],
            ])  # fmt: skip
        meta["recipes"][recipe] = {"overrides": recipe_overrides(recipe), "measured": rows}
        what = (
            "the paper's legacy single-head recipe (episode-level auxiliary classifier, beta 0.1)"
            if recipe == "paper"
            else "the dual-head recipe (per-frame V_bin, beta 1) on the legacy labels and window"
        )
        body += [
            f"## Measured here: {what}",
            "",
            f"Configuration `{cfg.name}` with {' '.join(recipe_overrides(recipe)) or 'nothing'} "
            f"over it (d_model {rcfg.model.d_model}, seq_len {rcfg.model.seq_len}, "
            f"{rcfg.model.n_views} views), at most {rcfg.train.max_epochs} epochs, patience "
            f"{rcfg.train.patience}. Each scheme's checkpoint is the one of best validation "
            "MSE on the MC-smooth target (the last column, the criterion); validation MSE and "
            "BCE are on each scheme's own target at that checkpoint; the other columns are on "
            "the held-out rollouts against the MC-smooth target.",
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
                    "val MSE (MC-smooth)",
                ],
                rows,
            ),
            "",
        ]
        for row in rows:
            print(recipe, "  ".join(fmt(c) for c in row))
    body += [
        "## The paper (Table III)",
        "",
        *table(
            ["scheme", "val loss", "rollout MAE", "mean V succ", "mean V fail", "Delta V"],
            [[shape, *paper] for shape, paper in PAPER.items()],
        ),
    ]
    body = [
        f"Store: `{args.store}` ({fs.n_episodes} episodes, {fs.n_rows} samples); encoder: "
        f"{fs.provenance()}.",
        f"Held-out rollout set: {len(heldout)} episodes ({n_success} successes, "
        f"{len(heldout) - n_success} failures), in neither training nor model selection; "
        f"validation (model selection): {len(val)} episodes; wall time {clock}.",
        f"Human-in-the-loop episodes left out (the paper's Table III data had none): "
        f"{len(hil)}" + (" (--include-hil keeps them)" if hil else "") + ".",
        "",
        *body,
    ]
    meta["wall_s"] = str(clock)
    cmd = "python experiments/exp_label_ablation.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    path = write_report(out, "Label-shape ablation (Table III)", cmd, body, meta)
    print(f"report: {path}")


if __name__ == "__main__":
    main()
