"""A small store projected once per step against its windows' gathered features.

`make_train` projects every store row once per step when the store has fewer rows than a batch
has window samples (B x S = 4,096 at the default shapes), instead of the B x S gathered samples.
This times one epoch of each, interleaved round by round (the order alternating) in one process
on the same random corpus, at the demo's shapes by default (1,840 rows, six views of 1,280:
EfficientNet-Lite0's width; the `sim-aloha` configuration otherwise), and prints each round's
windows/s and the median ratio, with XLA's FLOP count of each program (a loop body counted
once: about one step and the validation pass).

    python experiments/bench_project_store.py [--rows 1840] [--view-dim 1280] [--rounds 5]
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np
from bench_train import corpus

from vfjax.config import get_config, override
from vfjax.data import build_train_data
from vfjax.train import HParams, make_train


def epoch_runner(cfg, data, project_store: bool):
    trainer = make_train(cfg, data, project_store=project_store)
    assert trainer.projects_store == project_store
    hp = HParams.from_config(cfg)
    epoch = jax.jit(trainer.epoch, donate_argnums=0)
    state = jax.jit(trainer.init)(hp)
    flops = epoch.lower(state, hp, data).compile().cost_analysis()
    flops = (flops[0] if isinstance(flops, list) else flops)["flops"]
    state, m = epoch(state, hp, data)  # compile and warm up
    jax.block_until_ready(m)

    def run() -> float:
        nonlocal state
        t0 = time.perf_counter()
        state, m = epoch(state, hp, data)
        jax.block_until_ready(m)
        return time.perf_counter() - t0

    return run, trainer.steps_per_epoch, flops


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--rows", type=int, default=1840)
    ap.add_argument("--view-dim", type=int, default=1280)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    cfg = override(
        get_config("sim-aloha"), [f"model.view_dim={args.view_dim}", "model.matmul=float32"]
    )
    c, anns = corpus(cfg, args.rows)
    val = [0]
    data, _ = build_train_data(c, anns, cfg, n_stages=6, val_episodes=val)
    B, S = cfg.train.batch_size, cfg.model.seq_len
    n = int(data.features.shape[0])
    print(
        f"{n} store rows, {cfg.model.n_views} x {cfg.model.view_dim} features, batch {B} x "
        f"seq_len {S} = {B * S} window samples; devices {jax.devices()}"
    )
    runs = {}
    for name, flag in (("gathered windows", False), ("store once", True)):
        run, steps, flops = epoch_runner(cfg, data, flag)
        runs[name] = run
        print(
            f"{name:16s} {flops / 1e9:8.1f} GFLOP: XLA's count for the epoch program of {steps} steps (its loop body counted once)"
        )
    rates = {name: [] for name in runs}
    order = list(runs)
    for r in range(args.rounds):
        for name in order[:: -1 if r % 2 else 1]:
            seconds = runs[name]()
            rates[name].append(steps * B / seconds)
        print(
            f"round {r + 1}: "
            + ", ".join(f"{name} {rates[name][-1]:.0f} windows/s" for name in order)
        )
    ratio = np.array(rates["store once"]) / np.array(rates["gathered windows"])
    print(
        f"store once / gathered windows: median {np.median(ratio):.2f}x "
        f"(rounds {', '.join(f'{x:.2f}' for x in ratio)})"
    )


if __name__ == "__main__":
    main()
