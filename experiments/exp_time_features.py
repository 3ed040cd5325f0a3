"""What each time-feature choice costs (the training issue's question).

The paper feeds two time features: seconds since the start and the fraction of the episode
elapsed. The fraction needs the episode's length, which a live robot does not know. Three runs,
identical but for `model.time_features`:

    paper     (seconds, t / episode length)       trained and evaluated as the paper does
    horizon   (seconds, t / nominal horizon)      known online
    seconds   (seconds)                           known online

and the paper's run evaluated as it would have to run live ("paper, live": the nominal horizon
in place of the unknown length). The nominal horizon is `model.nominal_horizon_s` (default here:
the simulator's time limit, 36 s).

    python experiments/exp_time_features.py --store STORE --out OUT [--epochs 20]
"""

from __future__ import annotations

import sys

from vfjax.config import override
from vfjax.data import build_train_data, load_corpus
from vfjax.eval_run import run_inputs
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
from vfjax.predict import predict
from vfjax.run import fit
from vfjax.rundir import load_run
from vfjax.train import HParams, stack_members


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--horizon", type=float, default=36.0, help="model.nominal_horizon_s")
    args = p.parse_args(argv)
    clock = Clock()
    out = fresh(args.out)
    fs, cfg, stages, anns = inputs(args)
    corpus = load_corpus(fs)
    assets = run_assets(args, fs, stages)
    rows, results = [], {}
    val = stratified_val(fs, anns, args.val_fraction)
    for choice in ("paper", "horizon", "seconds"):
        c = override(
            cfg, [f"model.time_features={choice}", f"model.nominal_horizon_s={args.horizon}"]
        )
        data, split = build_train_data(corpus, anns, c, stages.n_stages, val_episodes=val)
        fit(c, data, split, stack_members([HParams.from_config(c)]),
            out / choice, assets=assets)  # fmt: skip
        run = load_run(out / choice)
        store, st, a = run_inputs(run)
        variants = [(choice, False)] + ([("paper, live", True)] if choice == "paper" else [])
        for name, live in variants:
            m = evaluate(predict(run, store, a, st.n_stages, live_time=live), n_boot=args.n_boot)
            results[name] = m
            v, d = m.value, m.detection
            rows.append([name, v.mse, v.mae, v.delta_v, v.voc_median, d.auroc,
                         d.average_precision, d.detected_share])  # fmt: skip
    ci = {k: m.ci.mse for k, m in results.items()}
    body = [
        f"Store: `{args.store}` ({fs.n_episodes} episodes); encoder: {fs.provenance()}.",
        f"Configuration `{cfg.name}`, at most {cfg.train.max_epochs} epochs, nominal horizon "
        f"{args.horizon} s; same split and seed for all three; wall time {clock}.",
        "",
        *table(
            [
                "time features",
                "val MSE",
                "val MAE",
                "Delta V",
                "VOC",
                "AUROC",
                "AP",
                "onsets flagged",
            ],
            rows,
        ),
        "",
        "Validation MSE with 95 % bootstrap intervals over episodes: "
        + "; ".join(
            f"{k} {c.estimate:.2e} [{c.low:.2e}, {c.high:.2e}]" for k, c in ci.items() if c
        ),
    ]
    meta = {"rows": rows, "metrics": {k: m.to_dict() for k, m in results.items()}}
    cmd = "python experiments/exp_time_features.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    path = write_report(out, "The cost of the time features", cmd, body, meta)
    print(f"report: {path}")


if __name__ == "__main__":
    main()
