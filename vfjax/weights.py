"""Per-frame policy-training weights from the critic (the paper's Table V): the schemes.

The four schemes floor human-takeover frames at `takeover_weight` (9) and leave takeover-free
episodes at 1; they differ only on the autonomous frames of takeover episodes:

    iwr      1                                   the intervention flag alone, no critic
    vf-mask  1[V_bin >= threshold]               0 where the binary head flags a failing frame
    soft     floor + (1 - floor) V_bin           a smooth mask, no threshold cliff
    awr      clip(exp(A_t / beta), w_min, w_max) A_t = V_mc(t + H_A) - V_mc(t)

H_A is a time: the paper's 50 frames at its 30 fps, 1.67 s (`WeightParams.horizon_s`), turned
into frames at each dataset's own rate (`WeightParams.at_fps`; `vf weights` reads the rate from
the dataset), so that a 10-fps dataset looks 17 frames ahead, not 50 (5 s). `horizon`, in
frames, overrides it where a caller means frames.

`SCHEME_FNS` is the registry: one function per scheme, all with the signature
`(takeover, v_mc, v_bin, params, episode) -> w` (a scheme ignores the signal it does not use),
as `vfjax.labels.SHAPES` is for the label shapes; `SCHEMES` is its names, `weights` dispatches
on `params.scheme`, and `iwr`, `vf_mask`, `soft`, `awr` are the same functions with only the
arguments each needs. They are pure, vectorised numpy over per-frame arrays: the frames of one
episode, or of many when `episode` (a per-frame episode id, contiguous per episode) is given;
horizons and the takeover-episode test never cross an episode boundary. `t + H_A` past an
episode's last frame is clamped to the last frame, so A_t -> 0 at the very end.

`hold` brings the critic's 2 Hz answers to every frame of the dataset (a causal hold); joining
a predictions file onto a dataset and the sidecar file are `vfjax.sidecar`'s. This module
imports no jax and no torch (numpy; matplotlib only inside `plot_schemes`).
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from vfjax.formats import atomic
from vfjax.formats.errors import VfError


class WeightsError(VfError):
    """Inputs that cannot be turned into weights; the message names the file, episode, problem."""


# ------------------------------------------------------------------------ per-frame signals


def _episode_ids(episode, n: int) -> np.ndarray:
    if episode is None:
        return np.zeros(n, np.int64)
    ep = np.asarray(episode)
    if ep.shape != (n,):
        raise WeightsError(f"episode must have one id per frame ({n}), got shape {ep.shape}")
    if n and len(np.unique(ep)) != 1 + np.count_nonzero(ep[1:] != ep[:-1]):
        raise WeightsError("each episode's frames must be contiguous")
    return ep


def _segments(episode, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(segment number per frame, position of each segment's first frame, with n appended)."""
    ep = _episode_ids(episode, n)
    starts = np.flatnonzero(np.concatenate([[True], ep[1:] != ep[:-1]])) if n else np.zeros(0, int)
    seg = np.cumsum(np.concatenate([[0], (ep[1:] != ep[:-1]).astype(np.int64)])) if n else ep
    return seg, np.append(starts, n)


def _flag(takeover) -> np.ndarray:
    flag = np.asarray(takeover)
    if flag.ndim != 1:
        raise WeightsError(f"takeover must be 1-D, got shape {flag.shape}")
    return flag.astype(bool)


def _signal(x, n: int, name: str) -> np.ndarray:
    v = np.asarray(x, dtype=np.float64)
    if v.shape != (n,):
        raise WeightsError(f"{name} must have one value per frame ({n}), got shape {v.shape}")
    return v


def takeover_episode(takeover, episode=None) -> np.ndarray:
    """Per frame: whether its episode has any takeover frame."""
    flag = _flag(takeover)
    seg, starts = _segments(episode, len(flag))
    if not len(flag):
        return flag
    return np.maximum.reduceat(flag, starts[:-1])[seg]


def hold(sample_frames, values, frames) -> np.ndarray:
    """Causal hold of one episode's samples onto its frames.

    Frame f takes the value of the last sample at or before it (`sample_frames` sorted, in the
    same units as `frames`, e.g. frame_index); frames before the first sample take the first.
    Interpolating instead would give frame f part of the next answer, up to one stride of the
    future, which no live critic has.
    """
    s = np.asarray(sample_frames)
    v = np.asarray(values)
    if s.ndim != 1 or s.shape != v.shape[:1] or not len(s):
        raise WeightsError("need one value per sample and at least one sample")
    if np.any(np.diff(s) <= 0):
        raise WeightsError("sample_frames must increase strictly")
    k = np.searchsorted(s, np.asarray(frames), side="right") - 1
    return v[np.maximum(k, 0)]


def advantage(v_mc, horizon: int = 50, episode=None) -> np.ndarray:
    """A_t = V_mc(min(t + H_A, last frame of t's episode)) - V_mc(t), per frame.

    Clamping at the last frame means the episode's final value stands in for the frames past
    it: the last H_A frames see only what remains of the rise (or fall) to the end, and A = 0 at
    the last frame itself.
    """
    v = np.asarray(v_mc, dtype=np.float64)
    if v.ndim != 1:
        raise WeightsError(f"v_mc must be 1-D, got shape {v.shape}")
    seg, starts = _segments(episode, len(v))
    last = starts[1:][seg] - 1
    return v[np.minimum(np.arange(len(v)) + int(horizon), last)] - v


# --------------------------------------------------------------------------- the schemes
# One signature for every scheme: (takeover, v_mc, v_bin, params, episode) -> w, per frame.


def _apply(flag: np.ndarray, w_auto: np.ndarray, params: WeightParams, episode) -> np.ndarray:
    """takeover_weight on takeover frames, w_auto on the autonomous frames the scheme acts on
    (those of takeover episodes, or all with `all_episodes`), 1 elsewhere."""
    acts = (np.ones_like(flag) if params.all_episodes else takeover_episode(flag, episode)) & ~flag
    w = np.ones(len(flag), np.float64)
    w[acts] = w_auto[acts]
    w[flag] = params.takeover_weight
    return w


def _iwr(takeover, v_mc, v_bin, p: WeightParams, episode) -> np.ndarray:
    flag = _flag(takeover)
    return _apply(flag, np.ones(len(flag)), p, episode)


def _vf_mask(takeover, v_mc, v_bin, p: WeightParams, episode) -> np.ndarray:
    flag = _flag(takeover)
    vb = _signal(v_bin, len(flag), "v_bin")
    return _apply(flag, (vb >= p.v_bin_threshold).astype(np.float64), p, episode)


def _soft(takeover, v_mc, v_bin, p: WeightParams, episode) -> np.ndarray:
    flag = _flag(takeover)
    vb = _signal(v_bin, len(flag), "v_bin")
    return _apply(flag, p.soft_floor + (1.0 - p.soft_floor) * vb, p, episode)


def _awr(takeover, v_mc, v_bin, p: WeightParams, episode) -> np.ndarray:
    flag = _flag(takeover)
    a = advantage(_signal(v_mc, len(flag), "v_mc"), p.frames(), episode)
    return _apply(flag, np.clip(np.exp(a / p.awr_beta), p.w_min, p.w_max), p, episode)


SchemeFn = Callable[[Any, Any, Any, "WeightParams", Any], np.ndarray]

# The paper's order (Table V); the names are what `vf weights --scheme` and WeightParams take.
SCHEME_FNS: dict[str, SchemeFn] = {
    "iwr": _iwr,
    "vf-mask": _vf_mask,
    "soft": _soft,
    "awr": _awr,
}
SCHEMES = tuple(SCHEME_FNS)


def scheme_fn(name: str) -> SchemeFn:
    """The registry's function for a scheme name, with a 'did you mean' for typos."""
    if name in SCHEME_FNS:
        return SCHEME_FNS[name]
    near = difflib.get_close_matches(name, SCHEMES, n=1)
    hint = f" (did you mean {near[0]!r}?)" if near else ""
    raise WeightsError(f"scheme must be one of {', '.join(SCHEMES)}, not {name!r}{hint}")


# ----------------------------------------------------------------------------- parameters
# awr's look-ahead in the paper: 50 frames of its 30-fps data.
PAPER_HORIZON_S = 50 / 30


@dataclass(frozen=True)
class WeightParams:
    """A scheme and its parameters (the paper's values are the defaults; `vf weights` has an
    option per field, with the field's default: tests/test_weights.py checks them)."""

    scheme: str = "awr"  # iwr, vf-mask, soft or awr (SCHEMES)
    takeover_weight: float = 9.0  # w on human-takeover frames, every scheme
    v_bin_threshold: float = 0.5  # vf-mask: w = 0 where V_bin < v_bin_threshold
    soft_floor: float = 0.1  # soft: w = floor + (1 - floor) V_bin
    horizon_s: float = PAPER_HORIZON_S  # awr: H_A in seconds (the paper: 50 frames at 30 fps)
    horizon: int | None = None  # awr: H_A in frames; None: horizon_s at the dataset's fps
    awr_beta: float = 0.3  # awr: temperature beta_awr
    w_min: float = 0.1  # awr: clip range of exp(A / beta)
    w_max: float = 9.0
    # False (the paper): takeover-free episodes keep w = 1. True: the critic weight applies to
    # the autonomous frames of every episode.
    all_episodes: bool = False

    def __post_init__(self):
        scheme_fn(self.scheme)
        finite = {k: v for k, v in asdict(self).items() if isinstance(v, float)}
        for name, value in finite.items():
            if not math.isfinite(value):
                raise WeightsError(f"{name} must be finite, got {value}")
        if self.takeover_weight < 0:
            raise WeightsError(f"takeover_weight must be >= 0, got {self.takeover_weight}")
        if not 0.0 <= self.v_bin_threshold <= 1.0:
            raise WeightsError(f"v_bin_threshold must be in [0, 1], got {self.v_bin_threshold}")
        if not 0.0 <= self.soft_floor <= 1.0:
            raise WeightsError(f"soft_floor must be in [0, 1], got {self.soft_floor}")
        if self.horizon is not None:
            if isinstance(self.horizon, bool) or not isinstance(self.horizon, int | np.integer):
                raise WeightsError(
                    f"horizon must be a whole number of frames, got {self.horizon!r}"
                )
            if self.horizon < 1:
                raise WeightsError(f"horizon must be >= 1 frame, got {self.horizon}")
        if not self.horizon_s > 0:
            raise WeightsError(f"horizon_s must be > 0 seconds, got {self.horizon_s}")
        if not self.awr_beta > 0:
            raise WeightsError(f"awr_beta must be > 0, got {self.awr_beta}")
        if not 0 <= self.w_min <= self.w_max:
            raise WeightsError(f"w_min must be in [0, w_max = {self.w_max}], got {self.w_min}")

    def at_fps(self, fps: float | None) -> WeightParams:
        """These parameters at a dataset's frame rate: `horizon` in frames (horizon_s x fps,
        rounded, at least 1) and `horizon_s` what those frames last, so that a sidecar records
        both as applied. With `horizon` given in frames it stays, and only horizon_s follows;
        without a rate (None) nothing changes."""
        if fps is None:
            return self
        if isinstance(fps, bool) or not (isinstance(fps, int | float) and 0 < fps < math.inf):
            raise WeightsError(f"fps must be a positive number of frames per second, got {fps!r}")
        frames = self.horizon if self.horizon is not None else max(1, round(self.horizon_s * fps))
        return replace(self, horizon=int(frames), horizon_s=frames / fps)

    def frames(self) -> int:
        """H_A in frames; an error naming the fix when it is still in seconds only."""
        if self.horizon is None:
            raise WeightsError(
                f"awr's horizon is {self.horizon_s:.3g} s: give the dataset's frame rate "
                "(WeightParams.at_fps(fps), or fps= to awr/weights) or horizon in frames"
            )
        return int(self.horizon)


def _params(params: WeightParams | None, scheme: str) -> WeightParams:
    return replace(params or WeightParams(), scheme=scheme)


def iwr(takeover, params: WeightParams | None = None, episode=None) -> np.ndarray:
    """IWR, the flag-only control: takeover_weight on takeover frames, 1 everywhere else."""
    return _iwr(takeover, None, None, _params(params, "iwr"), episode)


def vf_mask(takeover, v_bin, params: WeightParams | None = None, episode=None) -> np.ndarray:
    """vf-mask: w = 0 on autonomous frames of takeover episodes where V_bin < threshold."""
    return _vf_mask(takeover, None, v_bin, _params(params, "vf-mask"), episode)


def soft(takeover, v_bin, params: WeightParams | None = None, episode=None) -> np.ndarray:
    """soft: w = floor + (1 - floor) V_bin on autonomous frames of takeover episodes."""
    return _soft(takeover, None, v_bin, _params(params, "soft"), episode)


def awr(
    takeover, v_mc, params: WeightParams | None = None, episode=None, fps: float | None = None
) -> np.ndarray:
    """awr: w = clip(exp(A_t / beta), w_min, w_max) on autonomous frames of takeover episodes;
    `fps` turns the horizon in seconds into frames (or give `params.horizon` in frames)."""
    return _awr(takeover, v_mc, None, _params(params, "awr").at_fps(fps), episode)


def weights(
    takeover, v_mc, v_bin, params: WeightParams, episode=None, fps: float | None = None
) -> np.ndarray:
    """The weight of params.scheme, per frame (`fps`: as `awr`'s)."""
    return scheme_fn(params.scheme)(takeover, v_mc, v_bin, params.at_fps(fps), episode)


def p_eff(weight, takeover) -> float:
    """Intervention gradient share: sum of w over takeover frames / sum of w over all frames."""
    w = np.asarray(weight, dtype=np.float64)
    flag = _flag(takeover)
    total = w.sum()
    return float(w[flag].sum() / total) if total > 0 else float("nan")


def summarize(weight, takeover, params: WeightParams, episode=None, scored=None) -> dict[str, Any]:
    """What the paper reports for a weighted dataset, plus the counts behind it.

    `autonomous` means the frames the scheme acts on: autonomous frames of takeover episodes
    (of every episode with `all_episodes`), and of those only the `scored` ones (the frames the
    critic answered for; `--fill`ed episodes get the critic-free weight and would dilute the
    masked share and the weight range). `p_eff` is over every frame, as training sees them.
    `p_eff_iwr` is p_eff of IWR on the same frames, the control the paper matches p_eff against.
    """
    w = np.asarray(weight, dtype=np.float64)
    flag = _flag(takeover)
    in_to = takeover_episode(flag, episode)
    acts = (np.ones_like(flag) if params.all_episodes else in_to) & ~flag
    if scored is not None:
        acts &= np.asarray(scored, bool)
    _, starts = _segments(episode, len(flag))
    aw = w[acts]
    stats = (
        {
            "median": float(np.median(aw)),
            "min": float(aw.min()),
            "max": float(aw.max()),
            "mean": float(aw.mean()),
        }
        if aw.size
        else {"median": None, "min": None, "max": None, "mean": None}
    )
    n_to_eps = int(np.maximum.reduceat(flag, starts[:-1]).sum()) if len(flag) else 0
    return {
        "scheme": params.scheme,
        "params": asdict(params),
        "n_frames": len(w),
        "n_episodes": len(starts) - 1,
        "n_takeover_episodes": n_to_eps,
        "n_takeover_frames": int(flag.sum()),
        "n_autonomous_frames": int(acts.sum()),
        "masked_share": float(np.mean(aw == 0)) if aw.size else 0.0,
        "autonomous_weight": stats,
        "p_eff": p_eff(w, flag),
        "p_eff_iwr": p_eff(np.where(flag, params.takeover_weight, 1.0), flag),
        "weight_sum": float(w.sum()),
    }


def format_summary(s: dict[str, Any]) -> str:
    aw = s["autonomous_weight"]
    rng = (
        f"median {aw['median']:.3g} (range {aw['min']:.3g}-{aw['max']:.3g})"
        if aw["median"] is not None
        else "none"
    )
    lines = [
        f"scheme {s['scheme']}: {s['n_frames']} frames, {s['n_episodes']} episode(s) "
        f"({s['n_takeover_episodes']} with takeovers, {s['n_takeover_frames']} takeover frames)",
        f"  autonomous frames weighted by the scheme: {s['n_autonomous_frames']}, "
        f"masked (w = 0): {100 * s['masked_share']:.1f}%",
        f"  autonomous weights: {rng}",
        f"  intervention gradient share p_eff = {s['p_eff']:.3f} (IWR on the same frames: "
        f"{s['p_eff_iwr']:.3f})",
    ]
    if s.get("n_filled_episodes"):
        lines.append(f"  episodes without predictions, given IWR weights: {s['n_filled_episodes']}")
    return "\n".join(lines)


# ------------------------------------------------------------------------------ the figure


def plot_schemes(
    out: str | Path,
    takeover,
    v_mc,
    v_bin,
    params: WeightParams | None = None,
    fps: float = 1.0,
    title: str | None = None,
) -> Path:
    """The paper's weight-schemes figure for one episode's per-frame signals.

    Top: V_mc and p_fail = 1 - V_bin with the takeovers shaded. Below: vf-mask, soft and awr on
    a log weight axis against IWR's 1 / 9 step (dotted); w = 0 is drawn at the axis floor.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = params or WeightParams()
    flag = _flag(takeover)
    n = len(flag)
    vm, vb = _signal(v_mc, n, "v_mc"), _signal(v_bin, n, "v_bin")
    t = np.arange(n) / fps
    floor = min(0.05, p.w_min / 2, p.soft_floor / 2 if p.soft_floor > 0 else 0.05)
    top = max(p.takeover_weight, p.w_max) * 1.6
    w_iwr = iwr(flag, p)
    rows = [
        ("vf-mask", vf_mask(flag, vb, p), "tab:red"),
        ("soft", soft(flag, vb, p), "tab:green"),
        ("awr", awr(flag, vm, p, fps=fps), "tab:blue"),
    ]
    edges = np.diff(np.concatenate([[0], flag.astype(np.int8), [0]]))
    spans = list(zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1), strict=True))
    fig, axes = plt.subplots(4, 1, figsize=(11, 9), sharex=True)

    def shade(ax):
        for a, b in spans:
            ax.axvspan(a / fps, b / fps, color="0.85", lw=0)

    ax = axes[0]
    shade(ax)
    ax.plot(t, vm, color="tab:purple", label="$V_{mc}$")
    ax.plot(t, 1 - vb, color="tab:orange", label="$p_{fail} = 1 - V_{bin}$")
    ax.axhline(1 - p.v_bin_threshold, color="tab:orange", ls=":", lw=0.8)
    ax.set_ylim(-0.05, 1.05)
    ax.set_ylabel("critic")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title or "Per-frame policy-training weights (shaded: human takeover)")
    for ax, (name, w, color) in zip(axes[1:], rows, strict=True):
        shade(ax)
        ax.step(t, w_iwr, where="post", color="k", ls=":", lw=1, label="iwr")
        ax.step(t, np.maximum(w, floor), where="post", color=color, label=name)
        ax.set_yscale("log")
        ax.set_ylim(floor * 0.8, top)
        ax.set_ylabel("weight w")
        zero = np.mean(w[~flag] == 0) if (~flag).any() else 0.0
        note = f"masked {100 * zero:.0f}% of autonomous frames" if name == "vf-mask" else None
        ax.legend(loc="upper left", fontsize=8, title=note, title_fontsize=8)
    axes[-1].set_xlabel("time (s)" if fps != 1.0 else "frame")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic.atomic_open(out, "wb") as f:
        fig.savefig(f, dpi=110, format=out.suffix.lstrip(".") or None)
    plt.close(fig)
    return out


def example_episode(n: int = 600, fps: float = 10.0, stride_s: float = 0.5) -> dict[str, Any]:
    """A hand-made 60 s episode with two takeovers, for the figure and the docs.

    The value rises steadily, dips into each mistake (where V_bin falls and p_fail rises before
    the operator takes over) and recovers after the takeover repairs it. The critic answers every
    `stride_s`, held onto the frames as `vf weights` does.
    """
    t = np.arange(n) / fps
    v_mc = 0.08 + 0.88 * (t / t[-1]) ** 1.3
    v_bin = np.full(n, 0.95)
    takeover = np.zeros(n, bool)
    for onset, length, depth in ((18.0, 5.0, 0.12), (40.0, 4.0, 0.15)):
        lead = (t >= onset - 4.0) & (t < onset)
        ramp = np.clip((t - (onset - 4.0)) / 4.0, 0, 1)
        v_bin = np.where(lead, 0.95 - 0.85 * ramp, v_bin)
        inside = (t >= onset) & (t < onset + length)
        takeover |= inside
        v_bin = np.where(inside, 0.2 + 0.7 * (t - onset) / length, v_bin)
        v_mc = v_mc - depth * np.exp(-0.5 * ((t - onset + 0.5) / 2.5) ** 2)
    rng = np.random.default_rng(0)
    v_mc = np.clip(v_mc + 0.004 * rng.standard_normal(n), 0, 1)
    v_bin = np.clip(v_bin + 0.02 * rng.standard_normal(n), 0, 1)
    samples = np.arange(0, n, max(1, round(stride_s * fps)))
    frames = np.arange(n)
    return {
        "takeover": takeover,
        "v_mc": hold(samples, v_mc[samples], frames),
        "v_bin": hold(samples, v_bin[samples], frames),
        "fps": fps,
    }
