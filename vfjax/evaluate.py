"""Evaluation: the paper's metrics from a run's predictions, as typed records (numpy only).

`evaluate` turns predictions (`vfjax.predict`) into the figures a user reads before trusting the
critic (docs/evaluation.md says what each one means):

- value, on the validation episodes: MSE and MAE of `V_mc` against the run's labels, mean `V`
  on successful and on failed episodes and the separation `Delta V`; the same on the rollout
  episodes of the validation set (the paper's "rollout MAE"); value-order correlation on
  successes (GVL's VOC).
- detection on `p_fail = 1 - V_bin`, mistake frames positive and ignore-masked frames left out:
  AUROC, average precision, the threshold of a matched per-frame false-positive rate (5 %), and
  at it the onsets detected before they begin, the median lead of the first sustained alert,
  the same against takeover starts, counted both the project's way and the paper's (Table IV),
  false alarms per minute; episode-level detection as SAFE reports it; a split-conformal
  threshold and its coverage on held-out episodes.
- bootstrap confidence intervals over validation episodes for every headline figure.

The records are RUN/eval/metrics.json: their fields in the file's key order, a figure that is
undefined (NaN, infinite) held as None (the file's null), and `to_dict()` the file's content.
Writing files and reports is `vfjax.eval_run`'s.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from vfjax import metrics as M
from vfjax.predict import SIGNATURE_RULES, SIGNATURES, EpisodeInfo, Predictions

METRICS_FILE = "metrics.json"  # `Metrics.to_dict()` as JSON, in RUN/eval/ (export reads it)

# ------------------------------------------------------------------------------ the records


def _clean(obj):
    """JSON-safe: NaN and infinities become None, numpy scalars Python ones."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, float | np.floating):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def _plain(x):
    if isinstance(x, _Record):
        return x.to_dict()
    if isinstance(x, list):
        return [_plain(v) for v in x]
    if isinstance(x, dict):
        return {k: _plain(v) for k, v in x.items()}
    return x


class _Record:
    """A record of metrics.json: its fields are the keys, in order."""

    @classmethod
    def of(cls, **values):
        """The record with JSON-clean values (NaN, infinities: None), as the file holds them."""
        return cls(**{k: _clean(v) for k, v in values.items()})

    def to_dict(self) -> dict[str, Any]:
        return {f.name: _plain(getattr(self, f.name)) for f in fields(self)}


@dataclass(frozen=True)
class EpisodeCounts(_Record):
    evaluated: int
    success: int
    failure: int
    rollout: int  # policy-rollout (and human-in-the-loop) episodes
    with_mistakes: int


@dataclass(frozen=True)
class ValueMetrics(_Record):
    """The smooth head `V_mc` against its labels, per frame."""

    mse: float | None
    mae: float | None
    mean_v_success: float | None
    mean_v_fail: float | None
    delta_v: float | None
    rollout_mse: float | None
    rollout_mae: float | None
    rollout_episodes: int
    voc_median: float | None  # median value-order correlation on successes


@dataclass(frozen=True)
class DetectionMetrics(_Record):
    """The sharp head `p_fail` as a mistake detector, at the matched-FPR threshold."""

    frames: int  # scored frames (ignore-masked ones left out)
    positive_frames: int
    auroc: float | None
    average_precision: float | None
    fpr_target: float
    threshold: float | None
    fpr_at_threshold: float | None
    tpr_at_threshold: float | None
    onsets: int
    detected_before_share: float | None
    detected_share: float | None
    median_lead_s: float | None
    takeovers: int
    detected_before_takeover_share: float | None
    median_takeover_lead_s: float | None
    false_alarms: int
    negative_minutes: float | None
    false_alarms_per_minute: float | None
    sustain_samples: int
    window_s: float
    # The takeovers counted as the paper's Table IV counts them (`M.takeover_detection_paper`):
    # a sustained alert on at any sample of the window before the takeover (one raised earlier
    # and still on counts), the median lead over the detected takeovers only (positive). Last
    # and defaulted so that a metrics.json written before them still loads.
    paper_detected_before_takeover_share: float | None = None
    paper_median_takeover_lead_s: float | None = None
    # Counted per episode, as the paper's "one of twenty onset episodes": the episodes with a
    # mistake onset, and the share whose first onset had a sustained alert begin before it
    # (within the window), as `onset_episodes` matches it. The counts above are per onset or
    # per takeover: an episode with two takeovers counts twice there, once here.
    onset_episodes: int | None = None
    onset_episodes_detected_before_share: float | None = None


@dataclass(frozen=True)
class EpisodeLevelMetrics(_Record):
    """Failure detection per episode, as SAFE reports it."""

    failed_episodes: int
    failed_flagged_share: float | None
    mean_detection_time_frac: float | None
    clean_successes: int
    clean_success_flagged_share: float | None


@dataclass(frozen=True)
class ConformalHoldout(_Record):
    """A conformal threshold calibrated on half the episodes, measured on the other half."""

    threshold: float | None
    fpr: float | None
    calibration_episodes: int
    test_episodes: int


@dataclass(frozen=True)
class ConformalMetrics(_Record):
    alpha: float
    threshold: float | None  # None: too few good frames to promise the rate (never alerts)
    holdout: ConformalHoldout | None = None  # with two or more episodes

    @property
    def holdout_fpr(self) -> float | None:
        return self.holdout.fpr if self.holdout is not None else None

    def to_dict(self) -> dict[str, Any]:
        out = {"alpha": self.alpha, "threshold": self.threshold}
        if self.holdout is not None:
            out.update({f"holdout_{k}": v for k, v in self.holdout.to_dict().items()})
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ConformalMetrics:
        holdout = None
        if "holdout_threshold" in d:
            holdout = ConformalHoldout(**{f.name: d[f"holdout_{f.name}"]
                                          for f in fields(ConformalHoldout)})  # fmt: skip
        return cls(alpha=d["alpha"], threshold=d["threshold"], holdout=holdout)


@dataclass(frozen=True)
class Interval(_Record):
    """A 95 % percentile bootstrap interval over episodes."""

    estimate: float | None
    low: float | None
    high: float | None
    valid_draws: int  # resamples where the figure was defined


@dataclass(frozen=True)
class Intervals(_Record):
    """The headline figures' intervals; all None without a bootstrap (n_boot 0, one episode)."""

    mse: Interval | None = None
    mae: Interval | None = None
    delta_v: Interval | None = None
    auroc: Interval | None = None
    average_precision: Interval | None = None
    detected_before: Interval | None = None  # of DetectionMetrics.detected_before_share

    def to_dict(self) -> dict[str, Any]:
        return {k: v for k, v in super().to_dict().items() if v is not None}


@dataclass(frozen=True)
class MemberMetrics(_Record):
    """One member's own figures (an ensemble's members evaluated one by one)."""

    member: int
    mse: float | None
    mae: float | None
    delta_v: float | None
    mean_v_success: float | None
    mean_v_fail: float | None
    rollout_mae: float | None
    auroc: float | None
    average_precision: float | None


@dataclass(frozen=True)
class SignatureMetrics(_Record):
    """The median episode of one of the four rollout signatures."""

    episode: int
    count: int
    rule: str


@dataclass(frozen=True)
class AlertMetrics(_Record):
    """The alert a server deploys (copied into the export by `vf export`)."""

    threshold: float | None
    rule: str
    fpr: float
    conformal_threshold: float | None
    sustain_samples: int
    conformal_never_alerts: bool


@dataclass(frozen=True)
class EvaluatedRun(_Record):
    """Where the predictions came from: the run-level metrics.json only."""

    split_source: str
    run: str
    store: str
    config: str


@dataclass(frozen=True)
class Metrics(_Record):
    """Every figure of the report: RUN/eval/metrics.json."""

    encoder: str
    random_init_encoder: bool
    split: str
    episodes: EpisodeCounts
    n_members: int
    value: ValueMetrics
    detection: DetectionMetrics
    episode_level: EpisodeLevelMetrics
    conformal: ConformalMetrics
    ci: Intervals
    n_boot: int
    members: list[MemberMetrics]
    signatures: dict[str, SignatureMetrics | None]  # by name, in SIGNATURES order
    alert: AlertMetrics
    source: EvaluatedRun | None = None
    members_hparams: list[dict[str, Any]] | None = None  # the run's assets.json "members"

    def to_dict(self) -> dict[str, Any]:
        out = super().to_dict()
        source = out.pop("source")
        hparams = out.pop("members_hparams")
        if source is not None:
            out.update(source)
        if hparams is not None:
            out["members_hparams"] = hparams
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Metrics:
        """The records of a metrics.json (`to_dict`'s inverse)."""
        tail = [f.name for f in fields(EvaluatedRun)]
        return cls(
            encoder=d["encoder"],
            random_init_encoder=d["random_init_encoder"],
            split=d["split"],
            episodes=EpisodeCounts(**d["episodes"]),
            n_members=d["n_members"],
            value=ValueMetrics(**d["value"]),
            detection=DetectionMetrics(**d["detection"]),
            episode_level=EpisodeLevelMetrics(**d["episode_level"]),
            conformal=ConformalMetrics.from_dict(d["conformal"]),
            ci=Intervals(**{k: Interval(**v) for k, v in d["ci"].items()}),
            n_boot=d["n_boot"],
            members=[MemberMetrics(**m) for m in d["members"]],
            signatures={
                k: SignatureMetrics(**v) if v is not None else None
                for k, v in d["signatures"].items()
            },
            alert=AlertMetrics(**d["alert"]),
            source=EvaluatedRun(**{k: d[k] for k in tail}) if tail[0] in d else None,
            members_hparams=d.get("members_hparams"),
        )


def read_metrics(path: str | Path) -> Metrics:
    """A metrics.json written by `vf eval`."""
    return Metrics.from_dict(json.loads(Path(path).read_text()))


@dataclass(frozen=True)
class SweepRow(_Record):
    """One row of SWEEP/eval/results.csv: a member of a run, or a seed ensemble of the run."""

    group: str
    run: str
    slot: int | str  # the member's index in its run, or "ensemble"
    member: int | str  # its index in the sweep's group (as the sweep's results.csv has it)
    shape: str
    seed: Any
    best_epoch: Any
    val_mse_own_target: float | str | None  # best validation MSE on the member's own target
    mse: float | None
    mae: float | None
    delta_v: float | None
    mean_v_success: float | None
    mean_v_fail: float | None
    rollout_mae: float | None
    auroc: float | None
    average_precision: float | None
    ensemble_of_run: bool


# ------------------------------------------------------------------------------ metrics


def _value(cols, rows: np.ndarray, success: np.ndarray, v_mc: np.ndarray) -> M.ValueStats:
    """Value metrics over `rows`: a boolean mask or row indices (repeats count again, as a
    bootstrap resample needs)."""
    if not (rows.any() if rows.dtype == bool else len(rows)):
        return M.ValueStats.undefined()
    return M.value_metrics(v_mc[rows], cols["label_mc"][rows], success[rows])


def _detection_sets(cols, rows: np.ndarray):
    """(scored rows, positive) over `rows`: mistake frames positive, masked frames out."""
    scored = rows & (cols["mask_bin"] > 0)
    return scored, cols["label_bin"] < 0.5


def detection_frames(
    pred: Predictions, split: str, episode: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(p_fail, positive) of the scored frames of `split`'s labelled episodes (of `episode`
    alone, when given): what AUROC, AP and the PR and ROC curves rank (mistake frames positive,
    ignore-masked frames out)."""
    cols = pred.columns
    rows = np.zeros(len(cols["p_fail"]), bool)
    for e in pred.episodes:
        if e.split == split and e.outcome is not None and episode in (None, e.episode):
            rows[e.rows] = True
    scored, positive = _detection_sets(cols, rows)
    return cols["p_fail"][scored], positive[scored]


def _episode_alert(ep: EpisodeInfo, t, p, threshold, sustain) -> float | None:
    hits = np.flatnonzero(M.sustained_alerts(p[ep.rows] >= threshold, sustain))
    return float(t[ep.rows][hits[0]]) if len(hits) else None


def _onsets(
    eps, cols, p_fail, threshold, sustain, window_s, takeovers=False
) -> list[tuple[int, M.OnsetMatch]]:
    """Onset detection over episodes: (episode, match) for each episode's mistake onsets (or its
    takeover starts)."""
    out = []
    for ep in eps:
        onsets = ep.takeover_starts if takeovers else ep.onsets
        if onsets:
            t = cols["timestamp"][ep.rows]
            out += [
                (ep.episode, o)
                for o in M.onset_detection(
                    t, p_fail[ep.rows], onsets, threshold, min_samples=sustain, window_s=window_s
                )
            ]
    return out


@dataclass(frozen=True)
class OnsetEpisode:
    """One episode with a mistake, counted once (the paper's "one of twenty onset episodes"):
    its first onset and the first sustained alert that began within the window around it."""

    episode: int
    onset: float  # s, the episode's first mistake onset
    lead_s: float  # onset minus the alert's time (positive: before); NaN when none began
    before: bool  # an alert began within the window and before the onset


def onset_episodes(
    pred: Predictions, *, split: str, threshold: float, sustain: int = 2, window_s: float = 10.0
) -> list[OnsetEpisode]:
    """Each labelled episode of `split` with a mistake onset, its first onset matched as
    `evaluate` matches every onset (`vfjax.metrics.onset_detection`, at `threshold`)."""
    cols = pred.columns
    eps = [e for e in pred.episodes if e.split == split and e.outcome is not None and e.onsets]
    out = []
    for e in eps:
        first = min(e.onsets)
        (m,) = M.onset_detection(
            cols["timestamp"][e.rows], cols["p_fail"][e.rows], [first], threshold,
            min_samples=sustain, window_s=window_s,
        )  # fmt: skip
        out.append(OnsetEpisode(e.episode, first, m.lead_s, m.before))
    return out


def _paper_takeovers(eps, cols, p_fail, threshold, sustain, window_s) -> list[M.PaperTakeoverMatch]:
    """The takeover starts of every episode, counted as the paper counts them."""
    out = []
    for ep in eps:
        if ep.takeover_starts:
            out += M.takeover_detection_paper(
                cols["timestamp"][ep.rows], p_fail[ep.rows], ep.takeover_starts, threshold,
                min_samples=sustain, window_s=window_s,
            )  # fmt: skip
    return out


def _false_alarms(eps, cols, p_fail, threshold, sustain, matched):
    """Sustained alerts beginning on good frames, over the good frames' time; alerts matched to
    an onset or a takeover (`matched`: episode -> sample indices) are early warnings, not false."""
    alarms, minutes = 0, 0.0
    for ep in eps:
        sl = ep.rows
        negative = (cols["mask_bin"][sl] > 0) & (cols["label_bin"][sl] >= 0.5)
        exclude = np.zeros(ep.n_rows, bool)
        exclude[list(matched.get(ep.episode, ()))] = True
        a, m = M.false_alarms_per_minute(
            cols["timestamp"][sl], p_fail[sl], negative, threshold, sustain, exclude=exclude
        )
        alarms, minutes = alarms + a, minutes + m
    return alarms, minutes


def evaluate(
    pred: Predictions,
    *,
    fpr: float = 0.05,
    sustain: int = 2,
    window_s: float = 10.0,
    n_boot: int = 1000,
    seed: int = 0,
    split: str = "val",
) -> Metrics:
    """Every figure of the report, on the episodes of `split` (default the validation set)."""
    cols = pred.columns
    eps = [e for e in pred.episodes if e.split == split and e.outcome is not None]
    if not eps:
        raise ValueError(f"no labelled episode in the {split!r} split to evaluate on")
    rows = np.zeros(len(cols["v_mc"]), bool)
    for e in eps:
        rows[e.rows] = True
    success = np.zeros_like(rows)
    for e in eps:
        success[e.rows] = e.outcome == "success"
    rollout = rows & np.isin(cols["source"], ["rollout", "hil"])
    v_mc, p_fail = cols["v_mc"], cols["p_fail"]

    vs = _value(cols, rows, success, v_mc)
    roll = _value(cols, rollout, success, v_mc)
    vocs = [M.value_order_correlation(v_mc[e.rows]) for e in eps if e.outcome == "success"]
    vocs = [v for v in vocs if np.isfinite(v)]
    value = ValueMetrics.of(
        mse=vs.mse, mae=vs.mae, mean_v_success=vs.mean_v_success, mean_v_fail=vs.mean_v_fail,
        delta_v=vs.delta_v, rollout_mse=roll.mse, rollout_mae=roll.mae,
        rollout_episodes=int(sum(e.source in ("rollout", "hil") for e in eps)),
        voc_median=float(np.median(vocs)) if vocs else math.nan,
    )  # fmt: skip

    scored, positive = _detection_sets(cols, rows)
    s, y = p_fail[scored], positive[scored]
    threshold = M.threshold_at_fpr(s, y, fpr) if len(s) else math.nan
    onsets = _onsets(eps, cols, p_fail, threshold, sustain, window_s)
    leads = [o.lead_s for _, o in onsets if np.isfinite(o.lead_s)]
    # The paper's Table IV: was the takeover itself (the operator's reaction) preceded by an alert?
    # Counted twice: the project's way (the first alert that begins within the window, late ones
    # with a negative lead) and the paper's (an alert on in the window before; leads positive).
    takeovers = _onsets(eps, cols, p_fail, threshold, sustain, window_s, takeovers=True)
    t_leads = [o.lead_s for _, o in takeovers if np.isfinite(o.lead_s)]
    paper = _paper_takeovers(eps, cols, p_fail, threshold, sustain, window_s)
    p_leads = [o.lead_s for o in paper if o.detected]
    matched: dict[int, set[int]] = {}
    for episode, o in onsets + takeovers:
        if o.alert_index >= 0:
            matched.setdefault(episode, set()).add(o.alert_index)
    alarms, minutes = _false_alarms(eps, cols, p_fail, threshold, sustain, matched)
    first: dict[int, M.OnsetMatch] = {}  # each episode's first onset, as onset_episodes has it
    for episode, o in onsets:
        if episode not in first or o.onset < first[episode].onset:
            first[episode] = o
    detection = DetectionMetrics.of(
        frames=int(scored.sum()),
        positive_frames=int(y.sum()),
        auroc=M.auroc(s, y),
        average_precision=M.average_precision(s, y),
        fpr_target=fpr,
        threshold=threshold,
        fpr_at_threshold=float(np.mean(s[~y] >= threshold)) if (~y).any() else math.nan,
        tpr_at_threshold=float(np.mean(s[y] >= threshold)) if y.any() else math.nan,
        onsets=len(onsets),
        detected_before_share=(
            float(np.mean([o.before for _, o in onsets])) if onsets else math.nan
        ),
        detected_share=float(len(leads) / len(onsets)) if onsets else math.nan,
        median_lead_s=float(np.median(leads)) if leads else math.nan,
        takeovers=len(takeovers),
        detected_before_takeover_share=(
            float(np.mean([o.before for _, o in takeovers])) if takeovers else math.nan
        ),
        median_takeover_lead_s=float(np.median(t_leads)) if t_leads else math.nan,
        false_alarms=alarms,
        negative_minutes=minutes,
        false_alarms_per_minute=alarms / minutes if minutes > 0 else math.nan,
        sustain_samples=sustain,
        window_s=window_s,
        paper_detected_before_takeover_share=(
            float(np.mean([o.detected for o in paper])) if paper else math.nan
        ),
        paper_median_takeover_lead_s=float(np.median(p_leads)) if p_leads else math.nan,
        onset_episodes=len(first),
        onset_episodes_detected_before_share=(
            float(np.mean([o.before for o in first.values()])) if first else math.nan
        ),
    )

    # Episode level, as SAFE reports failure detection: is a failed rollout flagged at all, and
    # how far into it (the first sustained alert as a fraction of the episode's duration).
    t = cols["timestamp"]
    flagged = {e.episode: _episode_alert(e, t, p_fail, threshold, sustain) for e in eps}
    failed = [e for e in eps if e.outcome == "failure"]
    succeeded = [e for e in eps if e.outcome == "success" and not e.has_mistakes]
    times = [flagged[e.episode] / e.duration_s for e in failed if flagged[e.episode] is not None]
    episode_level = EpisodeLevelMetrics.of(
        failed_episodes=len(failed),
        failed_flagged_share=len(times) / len(failed) if failed else math.nan,
        mean_detection_time_frac=float(np.mean(times)) if times else math.nan,
        clean_successes=len(succeeded),
        clean_success_flagged_share=(
            float(np.mean([flagged[e.episode] is not None for e in succeeded]))
            if succeeded
            else math.nan
        ),
    )

    conformal_t, conformal = _conformal(eps, cols, p_fail, fpr, seed)

    def stat(name):
        def f(sample):
            # Row indices with repeats: an episode drawn twice weighs twice, as the bootstrap
            # over episodes means it to.
            r = np.concatenate([np.arange(e.first_row, e.first_row + e.n_rows) for e in sample])
            if name in ("mse", "mae", "delta_v"):
                return getattr(_value(cols, r, success, v_mc), name)
            sc = r[cols["mask_bin"][r] > 0]
            if name == "auroc":
                return M.auroc(p_fail[sc], positive[sc])
            if name == "average_precision":
                return M.average_precision(p_fail[sc], positive[sc])
            o = _onsets(sample, cols, p_fail, threshold, sustain, window_s)
            return float(np.mean([x.before for _, x in o])) if o else math.nan

        return f

    def counted(f, bar):
        def g(sample):
            bar.update()
            return f(sample)

        return g

    ci = Intervals()
    if n_boot > 0 and len(eps) > 1:
        intervals, names = {}, [f.name for f in fields(Intervals)]
        # the one long step of an evaluation: a bar on a terminal, nothing elsewhere
        bar = tqdm(
            total=len(names) * (n_boot + 1), desc="bootstrap", unit="draw", disable=None,
            leave=False, file=sys.stderr, dynamic_ncols=True,
        )  # fmt: skip
        for name in names:
            est, draws = M.bootstrap_draws(eps, counted(stat(name), bar), n_boot=n_boot, seed=seed)
            lo, hi = np.quantile(draws, [0.025, 0.975]) if len(draws) else (math.nan, math.nan)
            intervals[name] = Interval.of(estimate=est, low=lo, high=hi, valid_draws=len(draws))
        bar.close()
        ci = Intervals(**intervals)

    members = []
    for m in range(len(pred.member_v_mc)):
        vm = _value(cols, rows, success, pred.member_v_mc[m])
        pm = pred.member_p_fail[m]
        rm = _value(cols, rollout, success, pred.member_v_mc[m])
        members.append(MemberMetrics.of(
            member=m, mse=vm.mse, mae=vm.mae, delta_v=vm.delta_v,
            mean_v_success=vm.mean_v_success, mean_v_fail=vm.mean_v_fail, rollout_mae=rm.mae,
            auroc=M.auroc(pm[scored], y) if len(s) else math.nan,
            average_precision=M.average_precision(pm[scored], y) if len(s) else math.nan,
        ))  # fmt: skip

    signatures: dict[str, SignatureMetrics | None] = {}
    for name in SIGNATURES:
        kind = [e for e in eps if e.signature == name]
        if not kind:
            signatures[name] = None
            continue
        maes = [float(np.nanmean(np.abs(v_mc[e.rows] - cols["label_mc"][e.rows]))) for e in kind]
        pick = kind[int(np.argsort(maes)[len(maes) // 2])]  # the median episode, not the best
        signatures[name] = SignatureMetrics.of(
            episode=pick.episode, count=len(kind), rule=SIGNATURE_RULES[name]
        )

    counts = EpisodeCounts.of(
        evaluated=len(eps), success=sum(e.outcome == "success" for e in eps),
        failure=len(failed), rollout=value.rollout_episodes,
        with_mistakes=sum(bool(e.segments) for e in eps),
    )  # fmt: skip
    alert = AlertMetrics.of(
        threshold=threshold, rule="matched-fpr", fpr=fpr,
        conformal_threshold=conformal_t, sustain_samples=sustain,
        # null above means: too few good frames to promise the rate (it would never alert)
        conformal_never_alerts=bool(np.isinf(conformal_t)),
    )  # fmt: skip
    return Metrics.of(
        encoder=pred.encoder,
        random_init_encoder="RANDOM-INITIALISED" in pred.encoder,
        split=split,
        episodes=counts,
        n_members=len(pred.member_v_mc),
        value=value,
        detection=detection,
        episode_level=episode_level,
        conformal=conformal,
        ci=ci,
        n_boot=n_boot,
        members=members,
        signatures=signatures,
        alert=alert,
    )


def _conformal(eps, cols, p_fail, alpha, seed) -> tuple[float, ConformalMetrics]:
    """A split-conformal threshold on all evaluated negatives (the one to deploy; returned as
    computed, +inf included), and its coverage checked honestly: calibrated on half the
    episodes, measured on the other half."""

    def negatives(sample):
        r = np.zeros(len(p_fail), bool)
        for e in sample:
            r[e.rows] = True
        r &= (cols["mask_bin"] > 0) & (cols["label_bin"] >= 0.5)
        return p_fail[r]

    threshold = M.conformal_threshold(negatives(eps), alpha)
    holdout = None
    if len(eps) >= 2:
        order = np.random.default_rng(seed).permutation(len(eps))
        half = len(eps) // 2
        cal = [eps[i] for i in order[:half]]
        test = [eps[i] for i in order[half:]]
        t_cal = M.conformal_threshold(negatives(cal), alpha)
        neg = negatives(test)
        holdout = ConformalHoldout.of(
            threshold=t_cal,
            fpr=float(np.mean(neg >= t_cal)) if len(neg) else math.nan,
            calibration_episodes=len(cal),
            test_episodes=len(test),
        )
    return threshold, ConformalMetrics.of(alpha=alpha, threshold=threshold, holdout=holdout)
