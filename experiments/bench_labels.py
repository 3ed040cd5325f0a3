"""Label throughput: the jitted, vmapped labels vs the frame-by-frame transcription.

A corpus shaped like the paper's (1,427 episodes of about 150 samples, 6 stages, 6 % failures
with takeovers on some) is labelled once per shape. Prints episodes per second for both and
their ratio; both run in this process, one after the other. Run: `make bench`.
"""

import time

import jax
import numpy as np

from vfjax import labels as L
from vfjax import labels_np

rng = np.random.default_rng(0)
N_EPISODES, PAD, N_STAGES = 1427, 192, 6


def corpus():
    eps, meta = [], []
    for _ in range(N_EPISODES):
        n = int(rng.integers(110, PAD))
        t = np.arange(n) * 0.5
        fail = rng.random() < 0.06
        done = int(rng.integers(0, N_STAGES)) if fail else None
        flag = np.zeros(n, bool)
        if rng.random() < 0.1:
            s = int(rng.integers(10, n - 10))
            flag[s : s + int(rng.integers(2, 10))] = True
        eps.append(
            L.pack_episode(
                n,
                t,
                success=not fail,
                n_stages=N_STAGES,
                stages_done=done,
                takeover=flag,
                length=PAD,
            )
        )
        meta.append((n, done, flag, t))
    return L.stack(eps), meta


def main():
    batch, meta = corpus()
    run = jax.jit(L.batch_labels)
    t0 = time.perf_counter()
    jax.block_until_ready(run(batch, L.LabelParams.create()))
    compile_s = time.perf_counter() - t0

    jit_s = []
    for shape in L.SHAPE_NAMES:
        p = L.LabelParams.create(shape=shape)
        t0 = time.perf_counter()
        for _ in range(5):
            jax.block_until_ready(run(batch, p))
        jit_s.append((time.perf_counter() - t0) / 5)

    sub = meta[:200]  # the oracle is slow; time a subset and report per episode
    t0 = time.perf_counter()
    for shape in L.SHAPE_NAMES:
        for n, done, flag, t in sub:
            if done is None:
                labels_np.success_label(n, 0.99)
            else:
                labels_np.failure_label(shape, n, N_STAGES, done, 0.99)
            labels_np.takeover_targets(flag.tolist(), t.tolist())
    ref_per_ep = (time.perf_counter() - t0) / (len(sub) * len(L.SHAPE_NAMES))

    jit_per_ep = float(np.mean(jit_s)) / N_EPISODES
    print(f"devices: {jax.devices()}")
    print(f"corpus: {N_EPISODES} episodes padded to {PAD} samples")
    print(f"jit compile (first call, one program for all shapes): {compile_s:.2f} s")
    print(
        f"jitted batch labels:  {1 / jit_per_ep:12,.0f} episodes/s ({np.mean(jit_s) * 1e3:.1f} ms per corpus)"
    )
    print(f"frame-by-frame Python: {1 / ref_per_ep:12,.0f} episodes/s")
    print(f"speed-up: {ref_per_ep / jit_per_ep:.0f}x")


if __name__ == "__main__":
    main()
