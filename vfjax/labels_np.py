"""A frame-by-frame Python transcription of the paper's label equations.

Deliberately naive (a loop over frames, one `if` per case of each equation) so that it reads
like the paper: it is the oracle the tests hold `vfjax.labels` to, and the baseline that
`experiments/bench_labels.py` measures the jitted version against. Not for production use.
"""

from __future__ import annotations

import math


def success_label(n: int, gamma: float) -> list[float]:
    return [gamma ** (n - 1 - k) for k in range(n)]


def failure_label(
    shape: str, n: int, n_stages: int, stages_done: int, gamma: float, rho: float = 0.25
) -> list[float]:
    succ = success_label(n, gamma)
    c = stages_done / n_stages
    k_fail = (stages_done * n) // n_stages  # floor(c * N) without float rounding
    k_start = math.floor((1 - rho) * k_fail)
    out = []
    for k in range(n):
        if shape == "mc-smooth":
            if k <= k_fail:
                v = succ[k]
            else:
                v = gamma ** (n - 1 - k_fail) * gamma ** (k - k_fail)
        elif shape == "outcome-scaled":
            v = c * succ[k] if k < k_fail else 0.0
        elif shape == "cliff":
            v = succ[k] if k < k_fail else 0.0
        elif shape == "c-linear":
            alpha = k / k_fail if k_fail else 0.0
            v = (1 - alpha) * succ[k] + alpha * c if k < k_fail else 0.0
        elif shape == "c-late":
            if k < k_start:
                v = succ[k]
            elif k < k_fail:
                alpha = (k - k_start) / max(k_fail - k_start, 1)
                v = (1 - alpha) * succ[k] + alpha * c
            else:
                v = 0.0
        elif shape == "flat-zero":
            v = 0.0
        else:
            raise ValueError(shape)
        out.append(v)
    return out


def takeover_targets(
    flag: list[bool], t: list[float], lead_s: float = 1.5, ambiguous_s: float = 5.0
) -> tuple[list[int], list[int]]:
    """(v_bin, bin_mask) from a takeover flag alone, by listing segments and testing each frame."""
    onsets = [t[k] for k in range(len(flag)) if flag[k] and (k == 0 or not flag[k - 1])]
    v_bin, mask = [], []
    for k in range(len(flag)):
        bad = flag[k] or any(s - lead_s - 1e-4 <= t[k] < s for s in onsets)
        run_up = any(s - ambiguous_s - 1e-4 <= t[k] < s - lead_s - 1e-4 for s in onsets)
        v_bin.append(0 if bad else 1)
        mask.append(0 if (run_up and not bad) else 1)
    return v_bin, mask
