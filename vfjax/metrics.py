"""The paper's metrics and the detection figures around them (numpy; no JAX needed).

Value regression (the metrics section): MSE and MAE of `V_mc`, the mean value on successful and
on failed episodes and their separation `Delta V`. Detection on the binary head, with mistake
frames as positives (`p_fail = 1 - V_bin` the score) and ignore-masked frames left out: AUROC,
average precision, the threshold of a matched per-frame false-positive rate, and, at that
threshold, onsets detected before they begin, the lead of the first sustained alert, and false
alarms per minute; takeovers are also counted the way the paper's Table IV counts them.
Beyond the paper: value-order correlation on successes (GVL's VOC), a split-conformal alert
threshold, and bootstrap confidence intervals over episodes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ValueStats:
    """The value figures over some frames (NaN where undefined: no frames, no failures)."""

    mse: float
    mae: float
    mean_v_success: float
    mean_v_fail: float
    delta_v: float  # mean_v_success - mean_v_fail

    @classmethod
    def undefined(cls) -> ValueStats:
        return cls(math.nan, math.nan, math.nan, math.nan, math.nan)


def value_metrics(pred: np.ndarray, label: np.ndarray, success: np.ndarray) -> ValueStats:
    """MSE, MAE, mean V on success / failure frames and Delta V (frames of all episodes)."""
    pred, label, success = map(np.asarray, (pred, label, success))
    err = pred - label
    v_succ = float(pred[success].mean()) if success.any() else float("nan")
    v_fail = float(pred[~success].mean()) if (~success).any() else float("nan")
    return ValueStats(
        mse=float(np.mean(err**2)),
        mae=float(np.mean(np.abs(err))),
        mean_v_success=v_succ,
        mean_v_fail=v_fail,
        delta_v=v_succ - v_fail,
    )


def _ranks(x: np.ndarray) -> np.ndarray:
    """Average ranks (1-based) with ties sharing their mean rank."""
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x), float)
    ranks[order] = np.arange(1, len(x) + 1)
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    sums = np.bincount(inverse, weights=ranks)
    return (sums / counts)[inverse]


def auroc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve (the Mann-Whitney U statistic, ties counted half)."""
    score, positive = np.asarray(score, float), np.asarray(positive, bool)
    n_pos, n_neg = positive.sum(), (~positive).sum()
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    r = _ranks(score)
    return float((r[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def average_precision(score: np.ndarray, positive: np.ndarray) -> float:
    """AP = sum over thresholds of precision x recall increment (scikit-learn's definition)."""
    score, positive = np.asarray(score, float), np.asarray(positive, bool)
    if positive.sum() == 0:
        return float("nan")
    order = np.argsort(-score, kind="mergesort")
    s, y = score[order], positive[order]
    last = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1]  # last index of each distinct score
    tp = np.cumsum(y)[last]
    fp = (last + 1) - tp
    precision = tp / (tp + fp)
    recall = tp / positive.sum()
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def roc_curve(score, positive):
    """(false-positive rate, true-positive rate, thresholds), thresholds descending: at each
    distinct score t, the shares of negatives and positives with `score >= t`. One sort and
    cumulative sums, O(n log n) (NaN rates where a class is empty)."""
    score, positive = np.asarray(score, float), np.asarray(positive, bool)
    order = np.argsort(-score, kind="mergesort")
    s, y = score[order], positive[order]
    last = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1] if len(s) else np.zeros(0, int)
    tp = np.cumsum(y)[last]
    fp = (last + 1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        tpr, fpr = tp / positive.sum(), fp / (~positive).sum()
    return np.r_[0.0, fpr], np.r_[0.0, tpr], np.r_[np.inf, s[last]]


def threshold_at_fpr(score: np.ndarray, positive: np.ndarray, fpr: float = 0.05) -> float:
    """The lowest threshold whose per-frame false-positive rate (`score >= t` on negatives) is
    at most `fpr`: the paper's matched 5 % operating point."""
    neg = np.sort(np.asarray(score, float)[~np.asarray(positive, bool)])
    if len(neg) == 0:
        return float("-inf")
    k = int(np.floor(fpr * len(neg)))  # at most k negatives may reach the threshold
    if k == 0:
        return float(np.nextafter(neg[-1], np.inf))
    t = neg[len(neg) - k]
    # Ties at t would push the rate over fpr: step just above them.
    return float(t if np.sum(neg >= t) <= k else np.nextafter(t, np.inf))


def sustained_alerts(alert: np.ndarray, min_samples: int) -> np.ndarray:
    """True from the sample where `alert` has held for `min_samples` consecutive samples on.

    "Sustained" is configurable: 1 alerts on every crossing, 2 (the default elsewhere) ignores a
    single-sample blip. The returned mask marks the sample that completes each run and the
    rest of that run.
    """
    alert = np.asarray(alert, bool)
    # The length of the run each sample ends: its index minus that of the last False before it.
    index = np.arange(len(alert))
    last_off = np.maximum.accumulate(np.where(alert, -1, index)) if len(alert) else index
    return (index - last_off) >= min_samples


def alert_starts(alert: np.ndarray, min_samples: int) -> np.ndarray:
    """The samples where a sustained alert begins (the sample that completes each run): when a
    live monitor using this rule would raise it."""
    sustained = sustained_alerts(alert, min_samples)
    return sustained & ~np.r_[False, sustained[:-1]]


@dataclass(frozen=True)
class OnsetMatch:
    """One mistake onset (or takeover start) and the sustained alert matched to it."""

    onset: float  # s
    lead_s: float  # onset minus the alert's time (positive: before); NaN when none matched
    before: bool  # an alert matched and came before the onset
    alert_index: int  # the alert's sample within the episode, -1 when none


def onset_detection(
    t: np.ndarray,
    p_fail: np.ndarray,
    onsets: Sequence[float],
    threshold: float,
    *,
    min_samples: int = 2,
    window_s: float = 10.0,
) -> list[OnsetMatch]:
    """For each onset of one episode: the first sustained alert that *begins* in `[onset -
    window_s, onset + window_s]`, and its lead (onset minus the alert's time; positive means
    before the onset). An alert already raised before the window belongs to no onset (it is
    a false alarm where it began on good frames); `alert_index` is the sample of the matched
    alert, -1 when none."""
    t = np.asarray(t, float)
    starts = alert_starts(np.asarray(p_fail) >= threshold, min_samples)
    out = []
    for onset in onsets:
        hits = np.flatnonzero(starts & (t >= onset - window_s) & (t <= onset + window_s))
        lead = float(onset - t[hits[0]]) if len(hits) else float("nan")
        out.append(
            OnsetMatch(
                onset=float(onset),
                lead_s=lead,
                before=bool(len(hits) and lead > 0),
                alert_index=int(hits[0]) if len(hits) else -1,
            )
        )
    return out


@dataclass(frozen=True)
class PaperTakeoverMatch:
    """One takeover start counted as the paper's Table IV counts it."""

    onset: float  # s
    detected: bool  # a sustained alert was on at some sample of `[onset - window_s, onset)`
    lead_s: float  # onset minus the first such sample's time, in (0, window_s]; NaN if none


def takeover_detection_paper(
    t: np.ndarray,
    p_fail: np.ndarray,
    onsets: Sequence[float],
    threshold: float,
    *,
    min_samples: int = 2,
    window_s: float = 10.0,
) -> list[PaperTakeoverMatch]:
    """For each takeover start of one episode, the paper's "detected before takeover": was a
    sustained alert (`sustained_alerts`, the same rule) on at any sample in `[onset - window_s,
    onset)`? An alert raised earlier and still on when the window opens counts (unlike
    `onset_detection`, which matches only alerts that *begin* in its window). The lead is the
    onset minus the first sample in that window where the alert is on, so it is positive by
    construction, at most `window_s`; NaN when not detected."""
    t = np.asarray(t, float)
    on = sustained_alerts(np.asarray(p_fail) >= threshold, min_samples)
    out = []
    for onset in onsets:
        hits = np.flatnonzero(on & (t >= onset - window_s) & (t < onset))
        lead = float(onset - t[hits[0]]) if len(hits) else float("nan")
        out.append(PaperTakeoverMatch(onset=float(onset), detected=bool(len(hits)), lead_s=lead))
    return out


def false_alarms_per_minute(
    t: np.ndarray,
    p_fail: np.ndarray,
    negative: np.ndarray,
    threshold: float,
    min_samples: int = 2,
    exclude: np.ndarray | None = None,
) -> tuple[int, float]:
    """(alarms, minutes): sustained alerts that begin on negative frames, and the negative time
    they fall in. `exclude` marks alert samples attributed elsewhere (an early warning matched
    to a mistake onset or a takeover), which are not counted as false."""
    t, negative = np.asarray(t, float), np.asarray(negative, bool)
    starts = alert_starts(np.asarray(p_fail) >= threshold, min_samples)
    if exclude is not None:
        starts &= ~np.asarray(exclude, bool)
    dt = np.median(np.diff(t)) if len(t) > 1 else 0.0
    return int(np.sum(starts & negative)), float(negative.sum() * dt / 60.0)


def value_order_correlation(pred: np.ndarray) -> float:
    """Spearman rank correlation of predicted values with time within one episode (GVL's VOC)."""
    pred = np.asarray(pred, float)
    if len(pred) < 2 or np.all(pred == pred[0]):
        return float("nan")
    a, b = _ranks(pred), _ranks(np.arange(len(pred), dtype=float))
    return float(np.corrcoef(a, b)[0, 1])


def conformal_threshold(calibration_negatives: np.ndarray, alpha: float = 0.05) -> float:
    """Split-conformal alert threshold: on a fresh negative frame `P(score >= t) <= alpha`.

    The `ceil((n + 1)(1 - alpha))`-th smallest calibration score, exchangeability assumed; with
    too few calibration frames the threshold is +inf (never alert).
    """
    s = np.sort(np.asarray(calibration_negatives, float))
    n = len(s)
    k = int(np.ceil((n + 1) * (1 - alpha)))
    return float(np.nextafter(s[k - 1], np.inf)) if k <= n else float("inf")


def bootstrap_draws(
    per_episode: Sequence, statistic: Callable[[list], float], *, n_boot: int = 1000, seed: int = 0
) -> tuple[float, np.ndarray]:
    """(estimate, finite draws): the statistic on `n_boot` resamples of the episodes with
    replacement; a draw where the statistic is undefined (a resample with no positive frame for
    AUROC) is left out, so `len(draws)` says how many of `n_boot` counted."""
    items = list(per_episode)
    rng = np.random.default_rng(seed)
    est = float(statistic(items))
    draws = []
    for _ in range(n_boot):
        sample = [items[i] for i in rng.integers(0, len(items), len(items))]
        value = statistic(sample)
        if np.isfinite(value):
            draws.append(value)
    return est, np.asarray(draws, float)


def bootstrap_ci(
    per_episode: Sequence,
    statistic: Callable[[list], float],
    *,
    n_boot: int = 1000,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float, float]:
    """(estimate, low, high): a percentile bootstrap over episodes (resampled with replacement)."""  # fmt: skip
    est, draws = bootstrap_draws(per_episode, statistic, n_boot=n_boot, seed=seed)
    if not len(draws):
        return est, float("nan"), float("nan")
    lo, hi = np.quantile(draws, [(1 - level) / 2, (1 + level) / 2])
    return est, float(lo), float(hi)
