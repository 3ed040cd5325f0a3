"""Encode rate of each encoder family on the sim's frames: images per second, ratios in one run.

Six ALOHA views of 120 x 160 frames (the demo's `vf sim` size), batches of `--batch-size`
samples through `ViewEncoder.encode` (crop, resize, normalise, one forward pass), the variants
interleaved round by round so that the machine's drift hits them alike; the median round of
each, and its ratio to the baseline (the demo's former encoder: a random ViT-S/16 at 32 px).

    python experiments/bench_encoders.py [--rounds 5] [--batch-size 16] [--threads 2]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from features.encoders import ViewEncoder, load_encoder
from features.views import ALOHA_VIEWS

# (label, family, random_init, DINOv3 size, resolution)
VARIANTS = [
    ("dinov3 ViT-S/16, random, 32 px (baseline)", "dinov3", True, "vit-s16", 32),
    ("efficientnet-lite0, ImageNet, 128 px (the demo: 120 px frames up to 32 px)",
     "efficientnet-lite0", False, None, 128),
    ("efficientnet-lite0, ImageNet, 224 px (its native size)",
     "efficientnet-lite0", False, None, 224),
    ("dinov3 ViT-S/16, random, 224 px", "dinov3", True, "vit-s16", 224),
]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--batches", type=int, default=2, help="batches per variant per round")
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(0)
    cameras = sorted({v.camera for v in ALOHA_VIEWS.views})
    frames = {
        c: torch.randint(0, 256, (args.batch_size, 120, 160, 3), generator=gen, dtype=torch.uint8)
        for c in cameras
    }
    encoders = []
    for label, fam, random_init, size, res in VARIANTS:
        model, info = load_encoder(fam, size=size, random_init=random_init)
        enc = ViewEncoder(model, info, ALOHA_VIEWS, res)
        enc.encode(frames)  # warm-up: oneDNN's kernels are chosen on the first call
        encoders.append((label, enc))
    images = args.batch_size * len(ALOHA_VIEWS.views) * args.batches
    rates: dict[str, list[float]] = {label: [] for label, _ in encoders}
    for r in range(args.rounds):
        order = encoders if r % 2 == 0 else encoders[::-1]
        for label, enc in order:
            t0 = time.perf_counter()
            for _ in range(args.batches):
                enc.encode(frames)
            rates[label].append(images / (time.perf_counter() - t0))
    base = statistics.median(rates[VARIANTS[0][0]])
    print(f"torch {torch.__version__}, {args.threads} threads, {args.rounds} interleaved rounds "
          f"of {images} images (6 views x {args.batch_size} samples x {args.batches} batches)")  # fmt: skip
    print("| encoder | images/s (median) | range | vs baseline |")
    print("|---|---|---|---|")
    for label, values in rates.items():
        med = statistics.median(values)
        print(f"| {label} | {med:.1f} | {min(values):.1f}-{max(values):.1f} | {med / base:.3f}x |")


if __name__ == "__main__":
    main()
