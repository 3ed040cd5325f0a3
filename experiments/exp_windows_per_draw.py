"""What sharing frames between windows costs the critic (`train.windows_per_draw`).

The paper draws every window of a batch on its own. With `train.windows_per_draw=K` a draw is a
window end and the batch holds the K consecutive windows ending there, which share S + K - 1
frames, so the vision projection (half the model's FLOPs) runs once per frame; a batch then
holds batch_size / K independent draws. This trains the same configuration, split and seeds
once per K (the seeds of one K as one program) and evaluates every seed on its own:

    python experiments/exp_windows_per_draw.py --store STORE --out OUT [--k 1 4 16] [--seeds 3]

The steps' speed is `experiments/bench_train.py`'s question; this one is whether the critic
is as good after the same number of epochs.
"""

from __future__ import annotations

import sys

import jax
import numpy as np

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
from vfjax.run import fit, load_best_params
from vfjax.rundir import load_run
from vfjax.train import HParams, stack_members

HEADER = ["windows per draw", "draws per batch", "val MSE", "val MAE", "AUROC", "AP",
          "best epoch (mean)", "training wall time"]  # fmt: skip


def main(argv=None):
    p = parser(__doc__)
    p.add_argument("--k", type=int, nargs="+", default=[1, 4, 16], help="windows per draw")
    p.add_argument("--seeds", type=int, default=3, help="seeds per K (0, 1, ...)")
    args = p.parse_args(argv)
    clock = Clock()
    out = fresh(args.out)
    fs, cfg, stages, anns = inputs(args)
    corpus = load_corpus(fs)
    assets = run_assets(args, fs, stages)
    val = stratified_val(fs, anns, args.val_fraction)
    rows, per_k = [], {}
    metrics = ("mse", "mae", "auroc", "ap")
    for k in args.k:
        c = override(cfg, [f"train.windows_per_draw={k}"])
        data, split = build_train_data(corpus, anns, c, stages.n_stages, val_episodes=val)
        members = stack_members([HParams.from_config(c, seed=s) for s in range(args.seeds)])
        t = Clock()
        res = fit(c, data, split, members, out / f"k{k}", assets=assets)
        train_s = str(t)
        run = load_run(out / f"k{k}")
        store, st, a = run_inputs(run)
        best = load_best_params(out / f"k{k}", c, args.seeds)
        seeds = []
        for s in range(args.seeds):
            one = jax.tree.map(lambda x, s=s: x[s : s + 1], best)
            m = evaluate(predict(run, store, a, st.n_stages, params=one), n_boot=0)
            v, d = m.value, m.detection
            seeds.append([v.mse, v.mae, d.auroc, d.average_precision])
        seeds = np.asarray(seeds, float)
        mean, sd = seeds.mean(axis=0), seeds.std(axis=0, ddof=1) if args.seeds > 1 else 0 * seeds[0]
        per_k[k] = {
            "per_seed": dict(zip(metrics, seeds.T.tolist(), strict=True)),
            "best_epoch": res.best_epoch,
            "epochs_run": res.epochs_run,
            "train_wall": train_s,
        }
        rows.append(
            [k, c.train.batch_size // k]
            + [f"{mu:.4f} ± {s:.4f}" for mu, s in zip(mean, sd, strict=True)]
            + [f"{np.mean(res.best_epoch):.1f}", train_s]
        )
    body = [
        f"Store: `{args.store}` ({fs.n_episodes} episodes); encoder: {fs.provenance()}.",
        f"Configuration `{cfg.name}`, at most {cfg.train.max_epochs} epochs, batch "
        f"{cfg.train.batch_size}; the same split for every K; seeds 0..{args.seeds - 1}, each "
        f"evaluated on its own (mean ± sd over seeds); wall time {clock}.",
        "",
        *table(HEADER, rows),
    ]
    cmd = "python experiments/exp_windows_per_draw.py " + " ".join(
        sys.argv[1:] if argv is None else argv
    )
    path = write_report(out, "Windows that share frames", cmd, body, {"rows": rows, "k": per_k})
    print(f"report: {path}")


if __name__ == "__main__":
    main()
