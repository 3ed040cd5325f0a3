"""Per-frame ValueFormer labels, in pure JAX (jit- and vmap-able, no Python loop over frames).

One episode is a padded row of `L` samples (one every `stride_s` seconds) with `n <= L` real
ones; `episode_labels` turns its annotations into the four per-frame training targets:

- `v_mc`: the smooth value target. Successes follow the rising Monte Carlo curve
  `gamma^(N-1-k)` (paper Eq. label_success); failures follow one of the registered failure
  shapes (`SHAPES`), chosen by a *traced* index so that one compiled program holds them all.
  Severity-weighted mistake intervals (on the interval route only) and takeover segments (when
  the labels use takeovers) dip it multiplicatively with a trapezoid (`trapezoid`).
- `v_bin`: the sharp good-state target (1 = good, 0 = mistake). Single-point route:
  `1{t < t_fail}`; interval route: 0 inside any annotated interval (Eq. label_vbin). Takeover
  segments (`use_takeovers`, off by default: the paper's manual + intervention recipe only)
  are 0 from `lead_s` before their onset to their end.
- `bin_mask`: 1 where the binary loss counts; the ambiguous run-up
  `[t_start - ambiguous_s, t_start - lead_s)` before each takeover is left out.
- `weight`: the per-frame `V_mc` regression weight (`takeover_weight` on takeover frames).

All four are 0 on padding. Names follow docs/labels.md and shared/DESIGN.md.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from vfjax.config import SHAPE_NAMES, LabelConfig, shape_index

Array = jax.Array

# Sub-second slack on time comparisons: timestamps read from video containers are rarely exact
# multiples of the stride (0.49999 s), and a lead of 1.5 s must still cover three samples.
_TIME_EPS = 1e-4


# --------------------------------------------------------------------------- the label shapes
# One signature for every shape: (k, n, k_fail, c, gamma, rho) -> v, all arrays, so that
# `lax.switch` over a traced index can choose among them. k is the float sample index [L],
# n the number of samples, k_fail the failure frame, c = s_fail / N_s the partial credit.


def success_curve(k: Array, n: Array, gamma: Array) -> Array:
    """`gamma^(N-1-k)` (Eq. label_success): 1 on the last sample, `gamma^(N-1)` on the first."""
    return jnp.power(gamma, (n - 1) - k)


def _mc_smooth(k, n, k_fail, c, gamma, rho):
    # Eq. label_fail: the success curve up to k_fail, then decay by gamma per step from there.
    succ = success_curve(k, n, gamma)
    tail = success_curve(k_fail, n, gamma) * jnp.power(gamma, k - k_fail)
    return jnp.where(k <= k_fail, succ, tail)


def _outcome_scaled(k, n, k_fail, c, gamma, rho):
    # Scheme A: the whole pre-failure curve scaled by c, so v_0 already encodes the outcome.
    return jnp.where(k < k_fail, c * success_curve(k, n, gamma), 0.0)


def _cliff(k, n, k_fail, c, gamma, rho):
    # Scheme B: identical to success before k_fail, then 0 in one step.
    return jnp.where(k < k_fail, success_curve(k, n, gamma), 0.0)


def _alpha_mix(k, n, k_fail, c, gamma, k_start):
    # (1 - alpha) v_succ + alpha c with alpha running 0 -> 1 over [k_start, k_fail).
    alpha = jnp.clip((k - k_start) / jnp.maximum(k_fail - k_start, 1.0), 0.0, 1.0)
    mixed = (1.0 - alpha) * success_curve(k, n, gamma) + alpha * c
    return jnp.where(k < k_fail, mixed, 0.0)


def _c_linear(k, n, k_fail, c, gamma, rho):
    # Scheme C-linear: alpha = k / k_fail from the first frame.
    return _alpha_mix(k, n, k_fail, c, gamma, 0.0)


def _c_late(k, n, k_fail, c, gamma, rho):
    # Scheme C-late: the success curve until k_start = floor((1 - rho) k_fail), then the same
    # alpha-mix as C-linear over [k_start, k_fail); rho = 1 gives C-linear exactly.
    return _alpha_mix(k, n, k_fail, c, gamma, jnp.floor((1.0 - rho) * k_fail))


def _flat_zero(k, n, k_fail, c, gamma, rho):
    # The naive Monte Carlo label: V = 0 on every frame of a failed episode.
    return jnp.zeros_like(k)


ShapeFn = Callable[[Array, Array, Array, Array, Array, Array], Array]

# Order is part of the contract: a shape's index is what sweeps trace and checkpoints record.
SHAPES: dict[str, ShapeFn] = {
    "mc-smooth": _mc_smooth,
    "outcome-scaled": _outcome_scaled,
    "cliff": _cliff,
    "c-linear": _c_linear,
    "c-late": _c_late,
    "flat-zero": _flat_zero,
}
if tuple(SHAPES) != SHAPE_NAMES:  # the names are the configuration's, the functions these
    raise ImportError(f"vfjax.labels.SHAPES {tuple(SHAPES)} != vfjax.config.SHAPE_NAMES")


def k_fail_index(stages_done: Array, n_stages: Array, n: Array) -> Array:
    """`k_fail = floor(s_fail / N_s * N)`, in integer arithmetic so 4/6 of 147 is 98, not 97."""
    return (jnp.asarray(stages_done, jnp.int32) * n) // jnp.maximum(n_stages, 1)


def failure_curve(shape: Array, k: Array, n: Array, k_fail: Array, c: Array, gamma, rho) -> Array:
    """The failed-episode `V_mc` of the registered shape with (traced) index `shape`."""
    return jax.lax.switch(shape, tuple(SHAPES.values()), k, n, k_fail, c, gamma, rho)


def trapezoid(t: Array, start: Array, end: Array, ramp_s: Array) -> Array:
    """1 in the middle of [start, end), ramping linearly from 0 over `ramp_s` at both ends.

    The ramp is clipped to half the interval, so a short interval becomes a triangle; outside
    the interval the value is 0. This is the shape of the multiplicative severity dip.
    """
    ramp = jnp.maximum(jnp.minimum(ramp_s, (end - start) / 2.0), 1e-6)
    rise = jnp.clip((t - start) / ramp, 0.0, 1.0)
    fall = jnp.clip((end - t) / ramp, 0.0, 1.0)
    return jnp.where((t >= start) & (t < end), jnp.minimum(rise, fall), 0.0)


# ------------------------------------------------------------------------ inputs and outputs


@flax.struct.dataclass
class LabelParams:
    """The label settings as a pytree, so that a sweep can trace (and vmap) every one of them."""

    shape: Array  # int32 index into SHAPE_NAMES
    gamma: Array  # horizon discount (paper: 0.99)
    rho: Array  # C-late's late fraction (paper: 0.25)
    lead_s: Array  # lambda: takeover V_bin target shifted this much earlier (paper: 1.5 s)
    ambiguous_s: Array  # run-up before a takeover left out of the binary loss (paper: 5 s)
    takeover_weight: Array  # V_mc regression weight on takeover frames (paper: 0.5)
    takeover_severity: Array  # depth of the V_mc dip over a takeover segment
    dip_ramp_s: Array  # ramp of the trapezoid dip at each end of an interval
    use_intervals: Array  # bool: V_bin (and the severity dips) from mistake intervals, or the
    # single point (False: the intervals are not read)
    use_takeovers: Array  # bool: add takeover-derived segments (False ignores the flag)
    # bool: the second head's target is the episode's outcome at every frame (the single-head
    # recipe's auxiliary classifier) instead of the per-frame V_bin
    episode_bin: Array

    @classmethod
    def from_config(cls, cfg: LabelConfig, **overrides: Any) -> LabelParams:
        """The traced form of a `LabelConfig`; `overrides` replace fields by LabelParams'
        names (a sweep member's label values)."""
        values = dict(
            shape=cfg.shape,
            gamma=cfg.gamma,
            rho=cfg.rho,
            lead_s=cfg.lead_s,
            ambiguous_s=cfg.ambiguous_s,
            takeover_weight=cfg.takeover_weight,
            takeover_severity=cfg.takeover_severity,
            dip_ramp_s=cfg.dip_ramp_s,
            use_intervals=cfg.vbin_route == "intervals",
            use_takeovers=cfg.use_takeovers,
            episode_bin=cfg.bin_target == "episode",
        )
        unknown = set(overrides) - set(values)
        if unknown:
            raise ValueError(f"unknown label value(s) {sorted(unknown)} (known: {sorted(values)})")
        values |= overrides
        shape = values["shape"]
        index = shape_index(shape) if isinstance(shape, str) else int(shape)
        f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
        return cls(
            shape=jnp.asarray(index, jnp.int32),
            gamma=f32(values["gamma"]),
            rho=f32(values["rho"]),
            lead_s=f32(values["lead_s"]),
            ambiguous_s=f32(values["ambiguous_s"]),
            takeover_weight=f32(values["takeover_weight"]),
            takeover_severity=f32(values["takeover_severity"]),
            dip_ramp_s=f32(values["dip_ramp_s"]),
            use_intervals=jnp.asarray(values["use_intervals"], bool),
            use_takeovers=jnp.asarray(values["use_takeovers"], bool),
            episode_bin=jnp.asarray(values["episode_bin"], bool),
        )

    @classmethod
    def create(cls, **values: Any) -> LabelParams:
        """By LabelParams' field names; any left out take `LabelConfig`'s defaults."""
        return cls.from_config(LabelConfig(), **values)


@flax.struct.dataclass
class EpisodeInputs:
    """What the labels need of one episode, padded to `L` samples (`stack` adds a batch axis)."""

    n: Array  # int32: number of real samples
    t: Array  # float32 [L]: sample times in seconds from the episode start
    duration: Array  # float32: episode length in seconds (end of a takeover running to the end)
    success: Array  # bool: episode outcome
    stages_done: Array  # int32: s_fail, completed stages before the failure (failures only)
    n_stages: Array  # int32: N_s
    t_fail: Array  # float32: single-point failure time, NaN if not annotated
    intervals: Array  # float32 [M, 2]: mistake intervals [start, end), NaN rows unused
    severity: Array  # float32 [M]: per-interval V_mc dip depth in [0, 1]
    takeover: Array  # bool [L]: per-sample takeover flag


@flax.struct.dataclass
class Labels:
    v_mc: Array  # float32 [..., L]: smooth value target in [0, 1]
    v_bin: Array  # float32 [..., L]: 1 good state, 0 mistake
    bin_mask: Array  # float32 [..., L]: 1 where the binary loss counts
    weight: Array  # float32 [..., L]: V_mc regression weight
    valid: Array  # bool [..., L]: real (not padding) samples


# ------------------------------------------------------------------------------ the labels


def _takeover_geometry(flag: Array, t: Array, duration: Array):
    """Per sample: time to the next takeover onset, and the [start, end) of its own segment.

    Reverse cumulative minima / forward maxima over onset and offset times replace a loop over
    segments, so any number of takeovers per episode costs the same.
    """
    prev = jnp.concatenate([jnp.zeros((1,), bool), flag[:-1]])
    onset = flag & ~prev
    offset = ~flag & prev  # first sample after a run
    inf = jnp.asarray(jnp.inf, t.dtype)
    next_onset = jax.lax.cummin(jnp.where(onset, t, inf), reverse=True)
    seg_start = jax.lax.cummax(jnp.where(onset, t, -inf))
    seg_end = jax.lax.cummin(jnp.where(offset, t, inf), reverse=True)
    seg_end = jnp.where(jnp.isinf(seg_end), duration, seg_end)
    return next_onset - t, seg_start, seg_end


def episode_labels(ep: EpisodeInputs, p: LabelParams) -> Labels:
    """All per-frame targets of one episode; `jax.vmap` it over a stacked batch of episodes."""
    length = ep.t.shape[-1]
    k_int = jnp.arange(length, dtype=jnp.int32)
    k = k_int.astype(jnp.float32)
    valid = k_int < ep.n
    n = ep.n.astype(jnp.float32)

    # V_mc: success curve or the chosen failure shape.
    k_fail_i = k_fail_index(ep.stages_done, ep.n_stages, ep.n)
    k_fail = k_fail_i.astype(jnp.float32)
    c = ep.stages_done.astype(jnp.float32) / jnp.maximum(ep.n_stages, 1).astype(jnp.float32)
    fail = failure_curve(p.shape, k, n, k_fail, c, p.gamma, p.rho)
    v_mc = jnp.where(ep.success, success_curve(k, n, p.gamma), fail)

    # Manual V_bin. Single point: 1{t < t_fail} (1{k < k_fail} when only the stage is known).
    # Interval route: 0 inside any interval; an episode with no interval falls back to the
    # single point, so a failure annotated only in the single-point table still has mistakes.
    single = jnp.where(jnp.isnan(ep.t_fail), k_int < k_fail_i, ep.t < ep.t_fail)
    single = single | ep.success
    starts, ends = ep.intervals[:, 0:1], ep.intervals[:, 1:2]  # [M, 1]
    in_interval = (ep.t[None] >= starts) & (ep.t[None] < ends)  # NaN rows compare False
    has_intervals = jnp.any(~jnp.isnan(ep.intervals[:, 0]))
    by_interval = ~jnp.any(in_interval, axis=0)
    v_bin = jnp.where(p.use_intervals & has_intervals, by_interval, single)

    # Severity dip: V_mc * prod_j (1 - severity_j * trapezoid_j), on the interval route only:
    # the single-point route (the paper's headline recipe) takes neither V_bin nor V_mc from
    # the interval table.
    sev = jnp.where(p.use_intervals, jnp.nan_to_num(ep.severity), 0.0)[:, None]
    dips = 1.0 - sev * trapezoid(ep.t[None], starts, ends, p.dip_ramp_s)
    v_mc = v_mc * jnp.prod(jnp.where(jnp.isnan(starts), 1.0, dips), axis=0)

    # Takeover-derived segments: lead shift, ignore mask, regression weight, dip.
    flag = ep.takeover & p.use_takeovers & valid
    to_onset, seg_start, seg_end = _takeover_geometry(flag, ep.t, ep.duration)
    lead = (to_onset > 0) & (to_onset <= p.lead_s + _TIME_EPS)
    run_up = (to_onset > p.lead_s + _TIME_EPS) & (to_onset <= p.ambiguous_s + _TIME_EPS)
    v_bin = v_bin & ~(flag | lead)
    # Only frames still labelled good are left out: a frame that an annotation or another
    # takeover already marks as a mistake is known, not ambiguous.
    bin_mask = valid & ~(run_up & v_bin)
    # The single-head recipe's auxiliary target: the outcome, at every real frame.
    v_bin = jnp.where(p.episode_bin, ep.success, v_bin)
    bin_mask = jnp.where(p.episode_bin, valid, bin_mask)
    weight = jnp.where(flag, p.takeover_weight, 1.0)
    takeover_dip = p.takeover_severity * trapezoid(ep.t, seg_start, seg_end, p.dip_ramp_s)
    v_mc = v_mc * jnp.where(flag, 1.0 - takeover_dip, 1.0)

    zero = jnp.zeros_like(k)
    return Labels(
        v_mc=jnp.where(valid, jnp.clip(v_mc, 0.0, 1.0), zero),
        v_bin=jnp.where(valid, v_bin.astype(jnp.float32), zero),
        bin_mask=bin_mask.astype(jnp.float32),
        weight=jnp.where(valid, weight, zero),
        valid=valid,
    )


batch_labels = jax.vmap(episode_labels, in_axes=(0, None))
"""`episode_labels` over a stacked batch of episodes with one set of label parameters."""


# ---------------------------------------------------------------------- host-side packing


def pack_episode(
    n: int,
    t: np.ndarray,
    *,
    success: bool,
    n_stages: int,
    stages_done: int | None = None,
    t_fail: float | None = None,
    intervals: tuple[tuple[float, float, float], ...] = (),
    takeover: np.ndarray | None = None,
    duration: float | None = None,
    length: int | None = None,
    max_intervals: int = 3,
) -> EpisodeInputs:
    """Build the padded inputs of one episode from numpy data (host side, not traced).

    `t` holds the `n` sample times; `intervals` are (start_s, end_s, severity) triples;
    `duration` defaults to one stride past the last sample.
    """
    length = n if length is None else length
    if n < 1 or n > length:
        raise ValueError(f"an episode needs 1 <= n <= length samples, got n={n}, length={length}")
    if not success and stages_done is None:
        raise ValueError("a failed episode needs stages_done (s_fail)")
    if len(intervals) > max_intervals:
        raise ValueError(f"at most {max_intervals} intervals per episode, got {len(intervals)}")
    t = np.asarray(t, np.float32)[:n]
    if duration is None:
        duration = float(t[-1] + (t[1] - t[0] if n > 1 else 0.0))
    t_pad = np.zeros(length, np.float32)
    t_pad[:n] = t
    t_pad[n:] = t[-1]
    iv = np.full((max_intervals, 2), np.nan, np.float32)
    sev = np.zeros(max_intervals, np.float32)
    for j, (start, end, severity) in enumerate(intervals):
        iv[j] = (start, end)
        sev[j] = severity
    flag = np.zeros(length, bool)
    if takeover is not None:
        flag[:n] = np.asarray(takeover, bool)[:n]
    return EpisodeInputs(
        n=np.int32(n),
        t=t_pad,
        duration=np.float32(duration),
        success=np.bool_(success),
        stages_done=np.int32(0 if stages_done is None else stages_done),
        n_stages=np.int32(n_stages),
        t_fail=np.float32(np.nan if t_fail is None else t_fail),
        intervals=iv,
        severity=sev,
        takeover=flag,
    )


def inputs_from_annotation(
    annotation,
    t: np.ndarray,
    n_stages: int,
    *,
    takeover: np.ndarray | None = None,
    duration: float | None = None,
    length: int | None = None,
) -> EpisodeInputs:
    """Padded inputs of one episode from its `vfjax.formats.annotations.EpisodeAnnotation`.

    `t` are the episode's sample times (the feature store's `timestamp` rows, from 0).
    """
    failed = annotation.outcome == "failure"
    if failed and annotation.stages_done is None:
        raise ValueError(
            f"episode {annotation.episode} failed but has no completed-stage count: give it a "
            "failures.csv row with stages_done or a reason the task's matcher understands"
        )
    return pack_episode(
        len(t),
        t,
        success=not failed,
        n_stages=n_stages,
        stages_done=annotation.stages_done,
        t_fail=annotation.t_fail,
        intervals=tuple((iv.start_s, iv.end_s, iv.severity) for iv in annotation.intervals),
        takeover=takeover,
        duration=duration,
        length=length,
    )


def stack(episodes: list[EpisodeInputs]) -> EpisodeInputs:
    """Stack same-length episodes into one batch for `batch_labels`."""
    return jax.tree.map(lambda *xs: np.stack(xs), *episodes)


def synthetic_episode(
    n: int,
    n_stages: int,
    stages_done: int | None = None,
    stride_s: float = 0.5,
    **kwargs,
) -> EpisodeInputs:
    """An episode of `n` samples every `stride_s`; successful unless `stages_done` is given."""
    t = np.arange(n, dtype=np.float32) * stride_s
    return pack_episode(
        n, t, success=stages_done is None, n_stages=n_stages, stages_done=stages_done, **kwargs
    )
