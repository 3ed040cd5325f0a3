"""Encode throughput of the three paths of the paper's serving-cost table (images per second).

1. per-view batch-1 float32 with host copies: each view through the encoder alone, each CLS
   copied to the host before concatenation (the paper's original path);
2. all views batched on the device, float32 (TF32 on CUDA is a fourth line there);
3. the same under bfloat16 autocast.

The paper measured 2.0x for (2) and 4.1x for (3) over (1) on an RTX 5090, for one tick (one
sample, six views, ViT-L/16). The variants run interleaved in one process, so machine noise hits
them alike; the ratios are the figures that matter. The encoder is random-initialised: speed
does not depend on the weights.

    python experiments/bench_extract.py [--size vit-s16] [--resolution 224] [--samples 1]
"""

import argparse
import statistics
import time

import torch

from features.dinov3 import load_model
from features.encoders import ViewEncoder, pick_device
from features.views import ALOHA_VIEWS


def per_view_host_copies(encoder: ViewEncoder, frames: dict) -> torch.Tensor:
    samples = next(iter(frames.values())).shape[0]
    out = []
    for b in range(samples):
        parts = [
            encoder.embed(encoder.preprocess(j, frames[v.camera][b : b + 1])).cpu()
            for j, v in enumerate(encoder.views.views)
        ]
        out.append(torch.cat(parts, dim=-1))
    return torch.cat(out)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--size", default="vit-s16", help="vit-s16, vit-b16 or vit-l16")
    parser.add_argument("--resolution", type=int, default=224)
    parser.add_argument(
        "--samples", type=int, default=1, help="samples per call (the paper's tick: 1)"
    )
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default=None)
    args = parser.parse_args()

    device = pick_device(args.device)
    model, info = load_model(None, size=args.size, random_init=True)
    variants = {
        "per-view batch-1 float32, host copies": (False, False, per_view_host_copies),
        "all views batched, float32": (False, False, ViewEncoder.encode),
    }
    if device.type == "cuda":
        variants["all views batched, tf32"] = (False, True, ViewEncoder.encode)
    variants["all views batched, bf16 autocast"] = (True, True, ViewEncoder.encode)
    encoders = {
        name: ViewEncoder(model, info, ALOHA_VIEWS, args.resolution, device, bf16=bf16, tf32=tf32)
        for name, (bf16, tf32, _) in variants.items()
    }
    g = torch.Generator().manual_seed(0)
    frames = {
        c: torch.randint(0, 256, (args.samples, 480, 640, 3), dtype=torch.uint8, generator=g).to(
            device
        )
        for c in ALOHA_VIEWS.cameras
    }

    def timed(name: str) -> float:
        encoder, run = encoders[name], variants[name][2]
        # TF32 is a process-wide switch: set it for the variant about to run.
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = variants[name][1]
        start = time.perf_counter()
        run(encoder, frames)
        if device.type == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - start

    for name in variants:  # warm-up: first calls pay for allocation and kernel selection
        timed(name)
    times = {name: [] for name in variants}
    for _ in range(args.repeats):
        for name in variants:
            times[name].append(timed(name))
    images = args.samples * len(ALOHA_VIEWS.views)
    base = statistics.median(times[next(iter(variants))])
    print(
        f"DINOv3 {args.size} at {args.resolution} px, {images} images per call "
        f"({args.samples} samples x {len(ALOHA_VIEWS.views)} views), {device}, "
        f"{torch.get_num_threads()} threads, median of {args.repeats}"
    )
    for name, ts in times.items():
        t = statistics.median(ts)
        print(f"  {name:40s} {images / t:8.2f} images/s  {1000 * t:9.1f} ms/call  {base / t:5.2f}x")


if __name__ == "__main__":
    main()
