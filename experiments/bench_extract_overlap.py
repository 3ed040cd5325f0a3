"""Does decoding ahead of the encoder pay on the CPU, with the thread pools sized?

`vf extract` decodes the next episode's videos in a thread while the current one is encoded
(`--decode-ahead`, `features.extract.Options.prefetch`, default 1); until 2026-12-20 it decoded
in line on the CPU, after an early measurement had the CPU encoder about 6x slower beside a
running decoder, its OpenMP threads competing with FFmpeg's for the cores. This measures the store written end to end (`features.extract.extract`, the same
function `vf extract` runs) on a real LeRobot dataset in one process, the variants interleaved
so that machine noise hits them alike:

- in line, torch at every core (the CPU default before 2026-12-20);
- decoding one episode ahead, torch at every core (the default now);
- decoding one episode ahead, torch at one thread fewer (a core left to the decoder).

Only torch's pool is sized; the decoder's slice and dav1d threads stay at PyAV's defaults.

It prints each variant's median wall time, its ratio to the first, and whether the stores'
features are equal (they must be, to the encoder's own float noise across thread counts).

    python experiments/bench_extract_overlap.py [--dataset ../shared/datasets/g1_pick_bottle_v21]
        [--size vit-s16] [--resolution 224] [--batch-size 4] [--repeats 2]
        [--aloha-views] [--no-fewer-threads]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from features.dinov3 import load_model
from features.encoders import ViewEncoder, pick_device
from features.extract import DatasetSpec, Options, extract, plan
from features.views import View, ViewSet, load_views

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("VFJAX_SHARED", ROOT.parent / "shared"))


def views(camera: str) -> ViewSet:
    """The camera whole and one ROI of it (two views of one video: the decode is shared)."""
    return ViewSet((View("whole", camera), View("roi", camera, (0.3, 0.2, 0.7, 0.8))), "two views")


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--dataset", type=Path, default=SHARED / "datasets" / "g1_pick_bottle_v21")
    ap.add_argument("--camera", default="observation.images.cam_high")
    ap.add_argument("--size", default="vit-s16")
    ap.add_argument("--resolution", type=int, default=224)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument(
        "--aloha-views",
        action="store_true",
        help="the six ALOHA views `vf extract` uses by default (three cameras and an ROI of "
        "each; a simulated ALOHA dataset, as `vf demo` extracts) instead of two views of --camera",
    )
    ap.add_argument(
        "--no-fewer-threads",
        action="store_true",
        help="leave out the variant with torch at one thread fewer",
    )
    args = ap.parse_args()

    cores = len(os.sched_getaffinity(0))
    variants = [
        ("in line, torch at every core", 0, cores),
        ("decode 1 episode ahead, torch at every core", 1, cores),
        ("decode 1 episode ahead, torch at one thread fewer", 1, max(1, cores - 1)),
    ][: 2 if args.no_fewer_threads else 3]
    if args.aloha_views:
        view_set = load_views(None)
    else:
        view_set = views(args.camera)
    specs = [DatasetSpec.parse(str(args.dataset))]
    device = pick_device("cpu")
    model, info = load_model(None, size=args.size, random_init=True)
    encoder = ViewEncoder(model, info, view_set, args.resolution, device)
    times: dict[str, list[float]] = {name: [] for name, _, _ in variants}
    features: dict[str, np.ndarray] = {}
    tmp = Path(tempfile.mkdtemp(prefix="bench-extract-"))
    try:
        for rep in range(args.repeats):
            for name, prefetch, threads in variants:
                torch.set_num_threads(threads)
                options = Options(batch_size=args.batch_size, prefetch=prefetch, progress=False)
                out = tmp / f"store-{rep}-{prefetch}-{threads}"
                planned = plan(specs, view_set, options)
                t0 = time.perf_counter()
                report = extract(str(out), specs, view_set, encoder, options, planned)
                times[name].append(time.perf_counter() - t0)
                from vfjax.formats.store import open_store

                features.setdefault(name, np.asarray(open_store(str(out)).read("features")))
                print(f"repeat {rep} {name}: {times[name][-1]:.1f} s", flush=True)
                shutil.rmtree(out)
        n_rows = report.meta["n_rows"]
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    base_name = variants[0][0]
    base = statistics.median(times[base_name])
    print(
        f"\n{args.dataset.name}: {n_rows} samples, "
        f"{'the six ALOHA views' if args.aloha_views else f'2 views of {args.camera}'}, {args.size} at "
        f"{args.resolution} px, batch {args.batch_size}, {cores} cores, median of {args.repeats}"
    )
    print("| variant | wall time | samples/s | vs in line | features vs in line (max abs) |")
    print("|---|---|---|---|---|")
    for name, _, _ in variants:
        t = statistics.median(times[name])
        diff = float(
            np.max(
                np.abs(features[name].astype(np.float32) - features[base_name].astype(np.float32))
            )
        )
        print(f"| {name} | {t:.1f} s | {n_rows / t:.1f} | {base / t:.2f}x | {diff:.2e} |")


if __name__ == "__main__":
    main()
