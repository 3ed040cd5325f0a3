"""A sweep as one program against the same members run one after another, at the paper's shapes.

For S members (different seeds and label shapes), in one process: the wall time of one epoch
program over all S, vmapped (`train.members=vmap`) and `lax.map`ped (`train.members=map`, one
member after another inside the program), and of S single-member programs run in sequence, each
over the same fixed number of steps (compiles timed apart). Prints the three, their ratios and
the per-member throughput. `model.matmul` is float32 unless `--matmul` says otherwise (paper-main's
own `auto` would pick bf16 on a CPU with fast bf16). Run:
`python experiments/bench_sweep.py [--members 5 10] [--steps 3] [--matmul float32] [--repeats 1]`.
"""

import argparse
import time

import jax
import numpy as np

from experiments.bench_train import corpus
from vfjax.config import ABLATION_SHAPES, get_config, override
from vfjax.data import build_train_data
from vfjax.run import members_epoch
from vfjax.sweep import member_hparams
from vfjax.train import make_train, stack_members


def _steady(epoch, state, hps, data, repeats):
    """The median seconds of `repeats` further calls of `epoch` (steady state), and the state."""
    times = []
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        state, m = epoch(state, hps, data)
        jax.block_until_ready(m)
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), state


def timed_epoch(trainer, hps, data, strategy="vmap", repeats=1):
    """(steady-state seconds of one epoch of the members `hps`: the median of `repeats` calls
    after the first, seconds of the first call: compile and run)."""
    init = jax.jit(jax.vmap(trainer.init))
    epoch = jax.jit(members_epoch(trainer, strategy), donate_argnums=0)
    state = init(hps)
    t0 = time.perf_counter()
    state, m = epoch(state, hps, data)
    jax.block_until_ready(m)
    compile_and_run = time.perf_counter() - t0
    steady, _ = _steady(epoch, state, hps, data, repeats)
    return steady, compile_and_run


def timed_sequential(trainer, hps, data, repeats=1):
    """The S members of `hps` (a list of single-member HParams) one after another with the same
    compiled single-member program (one compile: a GPU sweep run as S separate runs would pay
    it S times): ([steady-state seconds of each member's epoch, the median of `repeats` calls],
    seconds of the first member's first call, compile and run)."""
    init = jax.jit(jax.vmap(trainer.init))
    epoch = jax.jit(members_epoch(trainer, "vmap"), donate_argnums=0)
    times, first = [], 0.0
    for i, hp in enumerate(hps):
        one = stack_members([hp])
        state = init(one)
        if i == 0:
            t0 = time.perf_counter()
            state, m = epoch(state, one, data)
            jax.block_until_ready(m)
            first = time.perf_counter() - t0
        steady, _ = _steady(epoch, state, one, data, repeats)
        times.append(steady)
    return times, first


def sweep_members(cfg, S):
    """S single-member HParams: seeds 0..S-1 cycling through the five label shapes."""
    values = [{"seed": i, "shape": ABLATION_SHAPES[i % 5]} for i in range(S)]
    return [member_hparams(cfg, v) for v in values]


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--members", type=int, nargs="+", default=[5, 10])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument(
        "--repeats", type=int, default=1, help="steady calls per variant (the median is shown)"
    )
    ap.add_argument(
        "--matmul",
        default="float32",
        choices=("float32", "bfloat16", "auto"),
        help="model.matmul (default float32, as docs/benchmarks.md's figures; paper-main's own "
        "default, auto, picks bf16 on CPUs with fast bf16)",
    )
    args = ap.parse_args()
    cfg = override(get_config("paper-main"), [f"model.matmul={args.matmul}"])
    c, anns = corpus(cfg)
    data, _ = build_train_data(c, anns, cfg, n_stages=6, val_episodes=[0])
    trainer = make_train(cfg, data, args.steps * cfg.train.batch_size)
    B = cfg.train.batch_size
    print(
        f"devices: {jax.devices()}; {args.steps} steps of batch {B} per member and epoch; "
        f"model.matmul={args.matmul}"
    )
    for S in args.members:
        hps = sweep_members(cfg, S)
        vm_s, vm_first = timed_epoch(trainer, stack_members(hps), data, "vmap", args.repeats)
        map_s, map_first = timed_epoch(trainer, stack_members(hps), data, "map", args.repeats)
        seq_s, seq_first = 0.0, 0.0
        for hp in hps:
            s, first = timed_epoch(trainer, stack_members([hp]), data, repeats=args.repeats)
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
