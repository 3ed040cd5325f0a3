"""Figures of the label shapes (the paper's label figures), drawn with matplotlib (Agg)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from vfjax import labels as L
from vfjax.config import ABLATION_SHAPES
from vfjax.formats import atomic

# The paper's label figures draw failures at the patty, cheese and lettuce stages of the
# six-stage sandwich task (stages done 1, 2 and 4).
FAILURE_STAGES = {"patty": 1, "cheese": 2, "lettuce": 4}


def _curve(n: int, n_stages: int, stages_done: int | None, shape: str, gamma: float):
    ep = L.synthetic_episode(n, n_stages, stages_done)
    return np.asarray(L.episode_labels(ep, L.LabelParams.create(shape=shape, gamma=gamma)).v_mc)


def _takeover_example():
    """A hand-made 40 s success with one takeover (20 s to 26 s) and a recovered mistake."""
    n, stride = 80, 0.5
    t = np.arange(n) * stride
    flag = (t >= 20.0) & (t < 26.0)
    ep = L.pack_episode(
        n, t, success=True, n_stages=4, takeover=flag, intervals=((8.0, 12.0, 0.4),)
    )
    out = L.episode_labels(ep, L.LabelParams.create(use_intervals=True))
    return t, flag, out


def plot_label_shapes(out: str | Path, frames: int = 133, n_stages: int = 6, gamma: float = 0.99):
    """The gamma panel, success vs flat-zero, each failure shape at three stages, takeovers."""
    k = np.arange(frames)
    fig, axes = plt.subplots(2, 4, figsize=(18, 8), sharex=False)
    ax = axes[0, 0]
    for g in (0.95, 0.99, 0.999):
        ax.plot(k, _curve(frames, n_stages, None, "mc-smooth", g), label=f"gamma = {g}")
    ax.set_title("Success curve vs discount")
    ax.legend()

    ax = axes[0, 1]
    ax.plot(k, _curve(frames, n_stages, None, "mc-smooth", gamma), "k--", label="success")
    ax.plot(k, _curve(frames, n_stages, 2, "flat-zero", gamma), color="tab:red", label="fail")
    ax.set_title("Naive flat-zero baseline")
    ax.legend()

    panels = [axes[0, 2], axes[0, 3], axes[1, 0], axes[1, 1], axes[1, 2]]
    for ax, shape in zip(panels, ABLATION_SHAPES, strict=True):
        ax.plot(k, _curve(frames, n_stages, None, shape, gamma), "k--", lw=1, label="success")
        for stage, done in FAILURE_STAGES.items():
            v = _curve(frames, n_stages, done, shape, gamma)
            k_fail = (done * frames) // n_stages
            ax.plot(k, v, label=f"fail at {stage} (peak {v[: k_fail + 1].max():.2f})")
        ax.set_title(shape + (" (ours)" if shape == "mc-smooth" else ""))
        ax.legend(fontsize=8)

    ax = axes[1, 3]
    t, flag, lab = _takeover_example()
    ax.fill_between(t, 0, 1, where=flag, color="tab:orange", alpha=0.15, label="takeover")
    ax.axvspan(8.0, 12.0, color="tab:purple", alpha=0.1, label="mistake (severity 0.4)")
    ax.plot(t, np.asarray(lab.v_mc), color="tab:green", label="V_mc target")
    ax.step(t, 1 - np.asarray(lab.v_bin), where="post", color="tab:orange", label="1 - V_bin")
    ignored = np.asarray(lab.bin_mask) == 0
    ax.plot(t[ignored], np.full(ignored.sum(), 0.5), "x", color="gray", label="ignored")
    ax.set_title("Takeover segment: lead, ignore mask, dip")
    ax.set_xlabel("seconds")
    ax.legend(fontsize=7)

    for ax in axes.flat[:-1]:
        ax.set_xlabel("sample k")
        ax.set_ylim(-0.02, 1.05)
    fig.suptitle(f"vfjax labels: N = {frames} samples, N_s = {n_stages} stages, gamma = {gamma}")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic.atomic_open(out, "wb") as f:  # PNG whatever the name, as before
        fig.savefig(f, dpi=90, format="png")
    plt.close(fig)
    return out
