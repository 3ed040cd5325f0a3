"""`vf sim`'s speed against its worker count: the same dataset written with 1, 2, ... worker
processes, one after another in this process's run; prints episodes per second, the speed-up
over one worker, and checks the datasets' frame tables are equal.

    python experiments/bench_sim.py                       # the demo's size: 120x160, 8 episodes
    python experiments/bench_sim.py --episodes 8 --workers 1,2 --height 120 --width 160

docs/benchmarks.md has the figures. The runs alternate nothing: run it on a quiet machine.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import features.sim  # noqa: F401  (before mujoco: it chooses headless GL)

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("SVT_LOG", "1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="transfer-cube")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    import datasets
    import pyarrow.parquet as pq

    from features.sim import generate

    datasets.disable_progress_bars()
    counts = [int(w) for w in args.workers.split(",")]
    print(
        f"vf sim --task {args.task} --episodes {args.episodes} at {args.height}x{args.width}, "
        f"{os.cpu_count()} CPUs"
    )
    root = Path(tempfile.mkdtemp(prefix="bench_sim-"))
    try:
        base, tables = None, []
        for w in counts:
            out = root / f"w{w}"
            t0 = time.perf_counter()
            rep = generate.generate(
                args.task,
                out,
                args.episodes,
                seed=args.seed,
                camera_hw=(args.height, args.width),
                workers=w,
            )
            dt = time.perf_counter() - t0
            base = base or dt
            tables.append(pq.read_table(sorted((out / "data").rglob("*.parquet"))))
            print(
                f"workers {w}: {dt:6.1f} s  {args.episodes / dt:5.3f} episodes/s  "
                f"{rep['frames']} frames  speed-up {base / dt:4.2f}x"
            )
            shutil.rmtree(out)
        same = all(t.equals(tables[0]) for t in tables)
        print(f"frame tables equal across worker counts: {same}")
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
