"""A sweep as one program against the same members run one after another, at the paper's shapes.

For S members (different seeds and label shapes), in one process: the wall time of one epoch
program over all S, vmapped (`train.members=vmap`) and `lax.map`ped (`train.members=map`, one
member after another inside the program), and of S single-member programs run in sequence, each
over the same fixed number of steps (compiles timed apart). Prints the three, their ratios and
the per-member throughput. Run: `python experiments/bench_sweep.py [--members 5 10] [--steps 3]`.
"""

import argparse
import time

import jax
from bench_train import corpus

from vfjax.config import ABLATION_SHAPES, get_config
from vfjax.data import build_train_data
from vfjax.run import members_epoch
from vfjax.sweep import member_hparams
from vfjax.train import make_train, stack_members


def timed_epoch(trainer, hps, data, strategy="vmap"):
    init = jax.jit(jax.vmap(trainer.init))
    epoch = jax.jit(members_epoch(trainer, strategy), donate_argnums=0)
    state = init(hps)
    t0 = time.perf_counter()
    state, m = epoch(state, hps, data)
    jax.block_until_ready(m)
    compile_and_run = time.perf_counter() - t0
    t0 = time.perf_counter()
    state, m = epoch(state, hps, data)
    jax.block_until_ready(m)
    return time.perf_counter() - t0, compile_and_run


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--members", type=int, nargs="+", default=[5, 10])
    ap.add_argument("--steps", type=int, default=3)
    args = ap.parse_args()
    cfg = get_config("paper-main")
    c, anns = corpus(cfg)
    data, _ = build_train_data(c, anns, cfg, n_stages=6, val_episodes=[0])
    trainer = make_train(cfg, data, args.steps * cfg.train.batch_size)
    B = cfg.train.batch_size
    print(f"devices: {jax.devices()}; {args.steps} steps of batch {B} per member and epoch")
    for S in args.members:
        values = [{"seed": i, "shape": ABLATION_SHAPES[i % 5]} for i in range(S)]
        hps = [member_hparams(cfg, v) for v in values]
        vm_s, vm_first = timed_epoch(trainer, stack_members(hps), data, "vmap")
        map_s, map_first = timed_epoch(trainer, stack_members(hps), data, "map")
        seq_s, seq_first = 0.0, 0.0
        for hp in hps:
            s, first = timed_epoch(trainer, stack_members([hp]), data)
            seq_s, seq_first = seq_s + s, seq_first + first
        windows = S * args.steps * B
        print(
            f"S={S:2d}: vmapped {vm_s:6.1f} s ({windows / vm_s:5.0f} windows/s, "
            f"{windows / vm_s / S:4.0f} per member); mapped {map_s:6.1f} s "
            f"({windows / map_s:5.0f} windows/s); sequential {seq_s:6.1f} s "
            f"({windows / seq_s:5.0f} windows/s); sequential / vmapped = {seq_s / vm_s:.2f}x, "
            f"sequential / mapped = {seq_s / map_s:.2f}x; first calls (compile + run): "
            f"vmapped {vm_first:.0f} s, mapped {map_first:.0f} s, sequential {seq_first:.0f} s"
        )


if __name__ == "__main__":
    main()
