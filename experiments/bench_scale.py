"""Evaluation, weights and labels at the paper's size and at 10x: time, peak memory, growth.

A synthetic corpus shaped like the paper's (1,427 episodes of 110 to 190 samples at 2 Hz, about
200k samples; 30 % failures with a mistake segment, 10 % with a takeover) is built in memory at
scale 1 and at `--scale` (default 10), and each step runs on it:

- evaluation: `vfjax.evaluate.evaluate` on every episode (all in the evaluated split), the point
  figures (`--n-boot 0`) and with a bootstrap of `--n-boot` resamples;
- weights: the predictions held onto a 30 fps frame table (`vfjax.sidecar.join`) and the four
  schemes' sidecar (`build_sidecar`), about 3M frames at scale 1;
- labels: the jitted, vmapped label pipeline (`vfjax.labels.batch_labels`) over the corpus.

Prints seconds, peak traced memory (numpy's allocations, via tracemalloc) and, per step, the ratio
of the large run to the small one next to the size ratio (about 10x for an O(n log n) step).
Run: `python experiments/bench_scale.py [--scale 10] [--n-boot 100]`; docs/reliability.md.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import jax
import numpy as np

from vfjax import labels as L
from vfjax.evaluate import evaluate
from vfjax.predict import EpisodeInfo, Predictions
from vfjax.sidecar import build_sidecar, join
from vfjax.weights import SCHEMES, WeightParams

N_EPISODES, STRIDE_S, FPS, N_STAGES = 1427, 0.5, 30, 6


def corpus(scale: int, seed: int = 0):
    """(Predictions, frame table, label inputs) of `scale` x 1,427 synthetic episodes."""
    rng = np.random.default_rng(seed)
    n_eps = N_EPISODES * scale
    lengths = rng.integers(110, 191, n_eps)
    fail = rng.random(n_eps) < 0.3
    take = rng.random(n_eps) < 0.1
    first = np.r_[0, np.cumsum(lengths)[:-1]]
    n = int(lengths.sum())
    ep = np.repeat(np.arange(n_eps), lengths)
    k = np.arange(n) - first[ep]
    t = k * STRIDE_S
    frac = k / lengths[ep]
    label_mc = np.where(fail[ep], 0.3 * frac, frac)
    onset = (0.6 * lengths * STRIDE_S)[ep]
    label_bin = np.where(fail[ep] & (t >= onset), 0.0, 1.0)
    takeover = take[ep] & (frac > 0.5) & (frac < 0.55)
    v_mc = np.clip(label_mc + rng.normal(0, 0.1, n), 0, 1)
    p_fail = np.clip(0.6 * (1 - label_bin) + rng.uniform(0, 0.5, n), 0, 1)
    frame_first = first * (FPS // 2)  # 15 frames per sample
    cols = {
        "episode": ep, "dataset": np.zeros(n, int), "episode_index": ep,
        "index": frame_first[ep] + k * (FPS // 2), "frame_index": k * (FPS // 2),
        "timestamp": t, "source": np.full(n, "rollout"), "split": np.full(n, "val"),
        "takeover": takeover, "v_mc": v_mc, "p_fail": p_fail, "v_bin": 1 - p_fail,
        "label_mc": label_mc, "label_bin": label_bin, "weight_mc": np.ones(n),
        "mask_bin": np.ones(n),
    }  # fmt: skip
    episodes = [
        EpisodeInfo(
            int(e), "rollout", "failure" if fail[e] else "success", "val", int(first[e]),
            int(lengths[e]), float(lengths[e] * STRIDE_S), stages_done=2 if fail[e] else None,
            segments=[(float(onset[first[e]]), float(lengths[e] * STRIDE_S))] if fail[e] else [],
            takeover_starts=[],
        )
        for e in range(n_eps)
    ]  # fmt: skip
    pred = Predictions(cols, v_mc[None], p_fail[None], episodes, "synthetic", STRIDE_S)
    # Every frame of the dataset at 30 fps; the predictions are every 15th.
    frames_per_ep = lengths * (FPS // 2)
    fe = np.repeat(np.arange(n_eps), frames_per_ep)
    fk = np.arange(int(frames_per_ep.sum())) - np.repeat(frame_first, frames_per_ep)
    f_take = np.zeros(len(fe), bool)
    f_take[cols["index"][takeover]] = True  # the flag on the sampled frames only
    frames = {
        "index": np.arange(len(fe)), "episode_index": fe, "frame_index": fk,
        "timestamp": fk / FPS, "takeover": f_take, "fps": float(FPS), "takeover_key": "intervention",
    }  # fmt: skip
    return pred, frames, lengths, fail, take


def label_inputs(lengths, fail, take):
    pad = int(lengths.max())
    eps = []
    for n, f, tk in zip(lengths, fail, take, strict=True):
        flag = np.zeros(n, bool)
        if tk:
            flag[n // 2 : n // 2 + 5] = True
        eps.append(
            L.pack_episode(
                int(n),
                np.arange(n) * STRIDE_S,
                success=not f,
                n_stages=N_STAGES,
                stages_done=2 if f else None,
                takeover=flag,
                length=pad,
            )
        )
    return L.stack(eps)


def measure(fn):
    """(seconds, peak MiB of traced allocations, result)."""
    tracemalloc.start()
    t0 = time.perf_counter()
    out = fn()
    seconds = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return seconds, peak / 2**20, out


def steps(scale: int, n_boot: int) -> dict[str, tuple[float, float]]:
    pred, frames, lengths, fail, take = corpus(scale)
    out = {"samples": (len(pred.columns["v_mc"]), len(frames["index"]))}
    out["evaluate, point figures"] = measure(lambda: evaluate(pred, n_boot=0))[:2]
    out[f"evaluate, bootstrap {n_boot}"] = measure(lambda: evaluate(pred, n_boot=n_boot))[:2]
    preds = {k: pred.columns[k] for k in ("episode", "dataset", "episode_index", "index",
                                          "frame_index", "takeover", "v_mc", "v_bin")}  # fmt: skip
    secs, mib, joined = measure(lambda: join(frames, preds, 0, "synthetic"))
    out["weights: hold onto frames"] = (secs, mib)
    for scheme in SCHEMES:
        out[f"weights: {scheme} sidecar"] = measure(
            lambda s=scheme: build_sidecar(joined, WeightParams(scheme=s))
        )[:2]
    batch = label_inputs(lengths, fail, take)
    run = jax.jit(L.batch_labels)
    params = L.LabelParams.create()
    jax.block_until_ready(run(batch, params))  # compile outside the measurement
    out["labels (jitted, compiled)"] = measure(lambda: jax.block_until_ready(run(batch, params)))[
        :2
    ]
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scale", type=int, default=10, help="the large corpus, in paper sizes")
    ap.add_argument("--n-boot", type=int, default=100, help="bootstrap resamples per figure")
    args = ap.parse_args()
    small, large = steps(1, args.n_boot), steps(args.scale, args.n_boot)
    (ns, fs), (nl, fl) = small.pop("samples"), large.pop("samples")
    print(f"devices: {jax.devices()}")
    print(f"paper size: {N_EPISODES} episodes, {ns:,} samples, {fs:,} frames at {FPS} fps")
    print(f"x{args.scale}: {N_EPISODES * args.scale} episodes, {nl:,} samples, {fl:,} frames")
    print(f"| step | x1 s | x1 peak MiB | x{args.scale} s | x{args.scale} peak MiB | time ratio "
          f"(size ratio {nl / ns:.1f}) |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    for name, (s1, m1) in small.items():
        s2, m2 = large[name]
        print(f"| {name} | {s1:.2f} | {m1:.0f} | {s2:.2f} | {m2:.0f} | {s2 / s1:.1f}x |")


if __name__ == "__main__":
    main()
