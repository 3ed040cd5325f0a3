"""Evaluation of a run: per-sample predictions, the paper's metrics, the alert threshold.

`predict` restores a run's best parameters (every member) and scores every row of its feature
store with windows ending at that row, exactly as training and validation built them.
`evaluate` turns those predictions into the figures a user reads before trusting the critic
(docs/evaluation.md says what each one means):

- value, on the validation episodes: MSE and MAE of `V_mc` against the run's labels, mean `V`
  on successful and on failed episodes and the separation `Delta V`; the same on the rollout
  episodes of the validation set (the paper's "rollout MAE"); value-order correlation on
  successes (GVL's VOC).
- detection on `p_fail = 1 - V_bin`, mistake frames positive and ignore-masked frames left out:
  AUROC, average precision, the threshold of a matched per-frame false-positive rate (5 %), and
  at it the onsets detected before they begin, the median lead of the first sustained alert,
  false alarms per minute; episode-level detection as SAFE reports it; a split-conformal
  threshold and its coverage on held-out episodes.
- bootstrap confidence intervals over validation episodes for every headline figure.

With several members (seeds of a sweep) the ensemble is the mean of the members'
probabilities, as the paper's deployed detector averages two seeds.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from vfjax import metrics as M
from vfjax.config import Config, config_from_dict

SIGNATURES = ("clean-success", "success-with-retry", "early-collapse", "stuck-scratching")
SIGNATURE_RULES = {
    "clean-success": "a success with no mistake segment (no interval, no takeover)",
    "success-with-retry": "a success with at least one mistake segment it recovered from",
    "early-collapse": "a failure after at least one completed stage (the value rises, then drops)",
    "stuck-scratching": "a failure with no completed stage (the value should stay low)",
}
PREDICTION_COLUMNS = (
    "episode", "dataset", "episode_index", "index", "frame_index", "timestamp", "source", "split",
    "takeover", "v_mc", "p_fail", "v_bin", "label_mc", "label_bin", "weight_mc", "mask_bin",
)  # fmt: skip


# ------------------------------------------------------------------------------ the run


@dataclass(frozen=True)
class RunInfo:
    run_dir: Path
    cfg: Config
    assets: dict[str, Any]
    n_members: int

    @property
    def encoder(self) -> str:
        return str(self.assets.get("encoder", "unknown encoder"))

    @property
    def store_url(self) -> str | None:
        return (self.assets.get("store") or {}).get("url")


def load_run(run_dir: Path) -> RunInfo:
    """A run directory's configuration and assets (no weights)."""
    run_dir = Path(run_dir).absolute()
    for name in ("config.json", "assets.json"):
        if not (run_dir / name).is_file():
            raise ValueError(f"{run_dir}: not a run directory (no {name}); train one with vf train")
    if not (run_dir / "checkpoints").is_dir():
        raise ValueError(f"{run_dir}: no checkpoints yet (has training run an epoch?)")
    cfg = config_from_dict(json.loads((run_dir / "config.json").read_text()))
    assets = json.loads((run_dir / "assets.json").read_text())
    return RunInfo(run_dir, cfg, assets, n_members=len(assets.get("members", [{}])))


# ------------------------------------------------------------------------------ predictions


@dataclass
class EpisodeInfo:
    """What evaluation needs to know about one episode besides its rows."""

    episode: int
    source: str
    outcome: str | None
    split: str  # train | val | left_out
    first_row: int
    n_rows: int
    duration_s: float
    stages_done: int | None = None
    segments: list[tuple[float, float]] = field(default_factory=list)  # mistake segments, s
    takeover_starts: list[float] = field(default_factory=list)  # operator takeovers, s
    annotated_mistakes: bool = False  # mistake intervals annotated (whatever the V_bin route)

    @property
    def rows(self) -> slice:
        return slice(self.first_row, self.first_row + self.n_rows)

    @property
    def onsets(self) -> list[float]:
        return [s for s, _ in self.segments]

    @property
    def has_mistakes(self) -> bool:
        return bool(self.segments) or self.annotated_mistakes or bool(self.takeover_starts)

    @property
    def signature(self) -> str | None:
        if self.outcome == "success":
            return "success-with-retry" if self.has_mistakes else "clean-success"
        if self.outcome == "failure":
            return "early-collapse" if (self.stages_done or 0) >= 1 else "stuck-scratching"
        return None


@dataclass
class Predictions:
    """Per-row columns (`PREDICTION_COLUMNS`, plus each member's `v_mc` and `p_fail`)."""

    columns: dict[str, np.ndarray]
    member_v_mc: np.ndarray  # [M, n]
    member_p_fail: np.ndarray  # [M, n]
    episodes: list[EpisodeInfo]
    encoder: str
    sample_dt: float  # the store's stride in seconds

    def table(self) -> dict[str, np.ndarray]:
        out = dict(self.columns)
        if len(self.member_v_mc) > 1:
            for m in range(len(self.member_v_mc)):
                out[f"v_mc_m{m}"] = self.member_v_mc[m]
                out[f"p_fail_m{m}"] = self.member_p_fail[m]
        return out


def _merge_segments(
    segments: Sequence[tuple[float, float]], gap: float
) -> list[tuple[float, float]]:
    """Sorted segments, overlapping ones (or ones closer than `gap`) merged into one event."""
    merged: list[list[float]] = []
    for s, e in sorted(segments):
        if merged and s <= merged[-1][1] + gap:
            merged[-1][1] = max(merged[-1][1], e)
        else:
            merged.append([s, e])
    return [(float(s), float(e)) for s, e in merged]


def mistake_segments(
    annotation,
    t: np.ndarray,
    takeover: np.ndarray,
    cfg: Config,
    end_s: float,
    n_stages: int | None = None,
) -> list[tuple[float, float]]:
    """The raw mistake events of an episode, by the same route as its `V_bin` labels: the
    annotated intervals (interval route, when the episode has any), else for a failure the
    single point (`[t_fail, end)`, or from the stage-derived `k_fail` sample when only the stage
    is known); plus takeovers if the labels use them; overlapping ones merged."""
    from vfjax.formats.annotations import takeover_segments

    segments: list[tuple[float, float]] = []
    if cfg.labels.vbin_route == "intervals" and annotation.intervals:
        segments = [(iv.start_s, iv.end_s) for iv in annotation.intervals]
    elif annotation.outcome == "failure":
        if annotation.t_fail is not None:
            segments.append((float(annotation.t_fail), end_s))
        elif annotation.stages_done is not None and n_stages:
            k_fail = int(annotation.stages_done) * len(t) // int(n_stages)  # labels.k_fail_index
            if k_fail < len(t):
                segments.append((float(t[k_fail]), end_s))
    if cfg.labels.use_takeovers and np.any(takeover):
        segments += takeover_segments(takeover, t, end_s)
    return _merge_segments(segments, gap=cfg.labels.lead_s)


def _predict_fn(cfg: Config, chunk: int):
    from vfjax.data import features_for
    from vfjax.model import ValueFormer
    from vfjax.windows import window_rows

    model = ValueFormer(cfg.model)
    S = cfg.model.seq_len

    @jax.jit
    def run(params_M, features, state, time, first_row, rows_C):
        def one(params):
            def step(_, r):
                win = window_rows(r, first_row[r], S)
                f = features_for(features[win], cfg.model)  # as training saw them
                v_mc, v_bin = model.apply({"params": params}, f, state[win], time[win])
                return None, (jax.nn.sigmoid(v_mc), jax.nn.sigmoid(v_bin))

            _, out = jax.lax.scan(step, None, rows_C.reshape(-1, chunk))
            return jax.tree.map(lambda x: x.reshape(-1), out)

        return jax.lax.map(one, params_M)  # members one after another: memory of one

    return run


def predict(
    run: RunInfo,
    store,
    annotations: dict[int, Any],
    n_stages: int,
    *,
    chunk: int = 256,
    params=None,
    live_time: bool = False,
    other_store: bool = False,
) -> Predictions:
    """Score every row of `store` with every member of `run` (`params`: the stacked best
    parameters, restored from the run when not given).

    `live_time`: compute the paper's fraction-of-episode time feature as a live robot would
    have to, with the nominal horizon (`model.nominal_horizon_s`) in place of the episode's
    unknown length; how much that costs is the time-feature experiment's question.

    The split is the run's own (its validation episodes, recorded at training), which must all
    be present and labelled; `other_store`: the store is not the one the run was trained on, so
    its episode ids mean other episodes and every labelled episode is evaluated ("val").
    """
    from vfjax.data import build_train_data, load_corpus
    from vfjax.formats.annotations import takeover_segments
    from vfjax.labels import Labels
    from vfjax.model import time_features
    from vfjax.run import load_best_params

    cfg = run.cfg
    arrays = store.load()
    corpus = load_corpus(store, arrays=arrays)
    if other_store:
        val_ids: list[int] = []
    else:
        val_ids = [int(e) for e in run.assets.get("split", {}).get("val", [])]
        if not val_ids:
            raise ValueError(
                f"{run.run_dir}: assets.json records no validation episodes, so there is no "
                "held-out set to evaluate on; pass --store to evaluate on another store"
            )
        in_store = {rec.episode for rec in corpus.episodes}
        missing = sorted(set(val_ids) - in_store)
        unlabelled = sorted((set(val_ids) & in_store) - set(annotations))
        if missing or unlabelled:
            raise ValueError(
                f"{run.run_dir}: the run's validation episodes "
                + (f"{missing} are not in the store {store.url}" if missing else "")
                + ("; " if missing and unlabelled else "")
                + (f"{unlabelled} have no annotation in the annotation directories given"
                   if unlabelled else "")
                + "; evaluate with the store and annotations the run was trained on"
            )  # fmt: skip
    data, data_split = build_train_data(corpus, annotations, cfg, n_stages, val_episodes=val_ids)
    if live_time and cfg.model.time_features == "paper":
        horizon = np.full(len(corpus.timestamp), cfg.model.nominal_horizon_s, np.float32)
        data = data.replace(time=time_features(corpus.timestamp, horizon, cfg.model))
    if params is None:
        params = load_best_params(run.run_dir, cfg, run.n_members)
    n = len(corpus.features)
    padded = -(-n // chunk) * chunk
    rows = jnp.asarray(np.minimum(np.arange(padded), n - 1), jnp.int32)
    fn = _predict_fn(cfg, chunk)
    v_mc, v_bin = jax.device_get(
        fn(params, data.features, data.state, data.time, data.first_row, rows)
    )
    v_mc, v_bin = np.asarray(v_mc)[:, :n], np.asarray(v_bin)[:, :n]

    from vfjax.data import row_labels
    from vfjax.labels import LabelParams

    lab: Labels = jax.device_get(jax.jit(row_labels)(data, LabelParams.from_config(cfg.labels)))
    train_set, val_set = set(data_split.train), set(data_split.val)
    ep_table = store.episodes
    episodes, split_col = [], np.empty(n, object)
    labelled = np.zeros(n, bool)
    for i, rec in enumerate(corpus.episodes):
        sl = slice(rec.first_row, rec.first_row + rec.n_rows)
        ann = annotations.get(rec.episode)
        if other_store:
            name = "val" if ann is not None else "left_out"
        else:
            name = (
                "train" if rec.episode in train_set
                else "val" if rec.episode in val_set else "left_out"
            )  # fmt: skip
        split_col[sl] = name
        labelled[sl] = ann is not None
        ts, flag, end = corpus.timestamp[sl], corpus.takeover[sl], float(rec.duration_s)
        try:
            segments = (
                mistake_segments(ann, ts, flag, cfg, end, n_stages) if ann is not None else []
            )
            takeovers = [s for s, _ in takeover_segments(flag, ts, end)] if flag.any() else []
        except ValueError as e:
            raise ValueError(
                f"{store.url}: episode {rec.episode} (episode_index "
                f"{ep_table['episode_index'][i]} of dataset {ep_table['dataset'][i]}): {e}"
            ) from None
        episodes.append(
            EpisodeInfo(
                episode=rec.episode,
                source=rec.source,
                outcome=ann.outcome if ann is not None else ep_table["outcome"][i],
                split=name,
                first_row=rec.first_row,
                n_rows=rec.n_rows,
                duration_s=rec.duration_s,
                stages_done=ann.stages_done if ann is not None else None,
                segments=segments,
                takeover_starts=takeovers,
                annotated_mistakes=bool(ann is not None and ann.intervals),
            )
        )

    def masked(x):
        return np.where(labelled, np.asarray(x, np.float64), np.nan)

    ep_idx = np.asarray(arrays["episode"])
    v_mc_mean, p_fail_members = v_mc.mean(0), 1.0 - v_bin
    columns = {
        "episode": np.asarray(ep_table["episode"])[ep_idx].astype(np.int64),
        "dataset": np.asarray(ep_table["dataset"])[ep_idx].astype(np.int64),
        "episode_index": np.asarray(ep_table["episode_index"])[ep_idx].astype(np.int64),
        "index": np.asarray(arrays["index"]).astype(np.int64),
        "frame_index": np.asarray(arrays["frame_index"]).astype(np.int64),
        "timestamp": corpus.timestamp.astype(np.float64),
        "source": np.asarray(ep_table["source"])[ep_idx].astype(str),
        "split": split_col.astype(str),
        "takeover": corpus.takeover.astype(bool),
        "v_mc": v_mc_mean.astype(np.float64),
        "p_fail": p_fail_members.mean(0).astype(np.float64),
        "v_bin": v_bin.mean(0).astype(np.float64),
        "label_mc": masked(lab.v_mc),
        "label_bin": masked(lab.v_bin),
        "weight_mc": masked(lab.weight),
        "mask_bin": masked(lab.bin_mask),
    }
    stride = float(store.meta["stride_s"])
    return Predictions(
        columns=columns,
        member_v_mc=v_mc.astype(np.float64),
        member_p_fail=p_fail_members.astype(np.float64),
        episodes=episodes,
        encoder=store.provenance(),
        sample_dt=stride,
    )


def members_subset(pred: Predictions, members: Sequence[int]) -> Predictions:
    """The predictions of an ensemble of some members only (means recomputed)."""
    idx = list(members)
    v_mc, p_fail = pred.member_v_mc[idx], pred.member_p_fail[idx]
    cols = dict(pred.columns, v_mc=v_mc.mean(0), p_fail=p_fail.mean(0), v_bin=1 - p_fail.mean(0))
    return Predictions(cols, v_mc, p_fail, pred.episodes, pred.encoder, pred.sample_dt)


def write_predictions(pred: Predictions, path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(pa.table(pred.table()), tmp)
    tmp.replace(path)


# ------------------------------------------------------------------------------ metrics


def _value(cols, rows: np.ndarray, success: np.ndarray, v_mc: np.ndarray) -> dict[str, float]:
    """Value metrics over `rows`: a boolean mask or row indices (repeats count again, as a
    bootstrap resample needs)."""
    if not (rows.any() if rows.dtype == bool else len(rows)):
        return {k: math.nan for k in ("mse", "mae", "mean_v_success", "mean_v_fail", "delta_v")}
    return M.value_metrics(v_mc[rows], cols["label_mc"][rows], success[rows])


def _detection_sets(cols, rows: np.ndarray):
    """(scored rows, positive) over `rows`: mistake frames positive, masked frames out."""
    scored = rows & (cols["mask_bin"] > 0)
    return scored, cols["label_bin"] < 0.5


def _episode_alert(ep: EpisodeInfo, t, p, threshold, sustain) -> float | None:
    hits = np.flatnonzero(M.sustained_alerts(p[ep.rows] >= threshold, sustain))
    return float(t[ep.rows][hits[0]]) if len(hits) else None


def _onsets(eps, cols, p_fail, threshold, sustain, window_s, takeovers=False):
    """Onset detection over episodes: each episode's mistake onsets (or its takeover starts)."""
    out = []
    for ep in eps:
        onsets = ep.takeover_starts if takeovers else ep.onsets
        if onsets:
            t = cols["timestamp"][ep.rows]
            out += [
                dict(o, episode=ep.episode)
                for o in M.onset_detection(
                    t, p_fail[ep.rows], onsets, threshold, min_samples=sustain, window_s=window_s
                )
            ]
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


def _finite(x: float) -> float | None:
    return float(x) if x is not None and np.isfinite(x) else None


def _clean(obj):
    """JSON-safe: NaN and infinities become null."""
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if isinstance(obj, float | np.floating):
        return _finite(float(obj))
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def evaluate(
    pred: Predictions,
    *,
    fpr: float = 0.05,
    sustain: int = 2,
    window_s: float = 10.0,
    n_boot: int = 1000,
    seed: int = 0,
    split: str = "val",
) -> dict[str, Any]:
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

    value = _value(cols, rows, success, v_mc)
    roll = _value(cols, rollout, success, v_mc)
    value["rollout_mse"], value["rollout_mae"] = roll["mse"], roll["mae"]
    value["rollout_episodes"] = int(sum(e.source in ("rollout", "hil") for e in eps))
    vocs = [M.value_order_correlation(v_mc[e.rows]) for e in eps if e.outcome == "success"]
    vocs = [v for v in vocs if np.isfinite(v)]
    value["voc_median"] = float(np.median(vocs)) if vocs else math.nan

    scored, positive = _detection_sets(cols, rows)
    s, y = p_fail[scored], positive[scored]
    threshold = M.threshold_at_fpr(s, y, fpr) if len(s) else math.nan
    onsets = _onsets(eps, cols, p_fail, threshold, sustain, window_s)
    leads = [o["lead_s"] for o in onsets if np.isfinite(o["lead_s"])]
    # The paper's Table IV: was the takeover itself (the operator's reaction) preceded by an alert?
    takeovers = _onsets(eps, cols, p_fail, threshold, sustain, window_s, takeovers=True)
    t_leads = [o["lead_s"] for o in takeovers if np.isfinite(o["lead_s"])]
    matched: dict[int, set[int]] = {}
    for o in onsets + takeovers:
        if o["alert_index"] >= 0:
            matched.setdefault(o["episode"], set()).add(o["alert_index"])
    alarms, minutes = _false_alarms(eps, cols, p_fail, threshold, sustain, matched)
    detection = {
        "frames": int(scored.sum()),
        "positive_frames": int(y.sum()),
        "auroc": M.auroc(s, y),
        "average_precision": M.average_precision(s, y),
        "fpr_target": fpr,
        "threshold": threshold,
        "fpr_at_threshold": float(np.mean(s[~y] >= threshold)) if (~y).any() else math.nan,
        "tpr_at_threshold": float(np.mean(s[y] >= threshold)) if y.any() else math.nan,
        "onsets": len(onsets),
        "detected_before_share": (
            float(np.mean([o["before"] for o in onsets])) if onsets else math.nan
        ),
        "detected_share": float(len(leads) / len(onsets)) if onsets else math.nan,
        "median_lead_s": float(np.median(leads)) if leads else math.nan,
        "takeovers": len(takeovers),
        "detected_before_takeover_share": (
            float(np.mean([o["before"] for o in takeovers])) if takeovers else math.nan
        ),
        "median_takeover_lead_s": float(np.median(t_leads)) if t_leads else math.nan,
        "false_alarms": alarms,
        "negative_minutes": minutes,
        "false_alarms_per_minute": alarms / minutes if minutes > 0 else math.nan,
        "sustain_samples": sustain,
        "window_s": window_s,
    }

    # Episode level, as SAFE reports failure detection: is a failed rollout flagged at all, and
    # how far into it (the first sustained alert as a fraction of the episode's duration).
    t = cols["timestamp"]
    flagged = {e.episode: _episode_alert(e, t, p_fail, threshold, sustain) for e in eps}
    failed = [e for e in eps if e.outcome == "failure"]
    succeeded = [e for e in eps if e.outcome == "success" and not e.has_mistakes]
    times = [flagged[e.episode] / e.duration_s for e in failed if flagged[e.episode] is not None]
    episode_level = {
        "failed_episodes": len(failed),
        "failed_flagged_share": len(times) / len(failed) if failed else math.nan,
        "mean_detection_time_frac": float(np.mean(times)) if times else math.nan,
        "clean_successes": len(succeeded),
        "clean_success_flagged_share": (
            float(np.mean([flagged[e.episode] is not None for e in succeeded]))
            if succeeded
            else math.nan
        ),
    }

    conformal = _conformal(eps, cols, p_fail, fpr, seed)

    def stat(name):
        def f(sample):
            # Row indices with repeats: an episode drawn twice weighs twice, as the bootstrap
            # over episodes means it to.
            r = np.concatenate([np.arange(e.first_row, e.first_row + e.n_rows) for e in sample])
            if name in ("mse", "mae", "delta_v"):
                return _value(cols, r, success, v_mc)[name]
            sc = r[cols["mask_bin"][r] > 0]
            if name == "auroc":
                return M.auroc(p_fail[sc], positive[sc])
            if name == "average_precision":
                return M.average_precision(p_fail[sc], positive[sc])
            o = _onsets(sample, cols, p_fail, threshold, sustain, window_s)
            return float(np.mean([x["before"] for x in o])) if o else math.nan

        return f

    ci = {}
    if n_boot > 0 and len(eps) > 1:
        for name in ("mse", "mae", "delta_v", "auroc", "average_precision", "detected_before"):
            est, draws = M.bootstrap_draws(eps, stat(name), n_boot=n_boot, seed=seed)
            lo, hi = np.quantile(draws, [0.025, 0.975]) if len(draws) else (math.nan, math.nan)
            ci[name] = {"estimate": est, "low": lo, "high": hi, "valid_draws": len(draws)}

    members = []
    for m in range(len(pred.member_v_mc)):
        vm = _value(cols, rows, success, pred.member_v_mc[m])
        pm = pred.member_p_fail[m]
        rm = _value(cols, rollout, success, pred.member_v_mc[m])
        members.append({
            "member": m, "mse": vm["mse"], "mae": vm["mae"], "delta_v": vm["delta_v"],
            "mean_v_success": vm["mean_v_success"], "mean_v_fail": vm["mean_v_fail"],
            "rollout_mae": rm["mae"],
            "auroc": M.auroc(pm[scored], y) if len(s) else math.nan,
            "average_precision": M.average_precision(pm[scored], y) if len(s) else math.nan,
        })  # fmt: skip

    signatures = {}
    for name in SIGNATURES:
        kind = [e for e in eps if e.signature == name]
        if not kind:
            signatures[name] = None
            continue
        maes = [float(np.nanmean(np.abs(v_mc[e.rows] - cols["label_mc"][e.rows]))) for e in kind]
        pick = kind[int(np.argsort(maes)[len(maes) // 2])]  # the median episode, not the best
        signatures[name] = {
            "episode": pick.episode,
            "count": len(kind),
            "rule": SIGNATURE_RULES[name],
        }

    return _clean({
        "encoder": pred.encoder,
        "random_init_encoder": "RANDOM-INITIALISED" in pred.encoder,
        "split": split,
        "episodes": {
            "evaluated": len(eps), "success": sum(e.outcome == "success" for e in eps),
            "failure": len(failed), "rollout": value["rollout_episodes"],
            "with_mistakes": sum(bool(e.segments) for e in eps),
        },
        "n_members": len(pred.member_v_mc),
        "value": value,
        "detection": detection,
        "episode_level": episode_level,
        "conformal": conformal,
        "ci": ci,
        "n_boot": n_boot,
        "members": members,
        "signatures": signatures,
        "alert": {
            "threshold": threshold, "rule": "matched-fpr", "fpr": fpr,
            "conformal_threshold": conformal["threshold"], "sustain_samples": sustain,
            # null above means: too few good frames to promise the rate (it would never alert)
            "conformal_never_alerts": bool(np.isinf(conformal["threshold"])),
        },
    })  # fmt: skip


def _conformal(eps, cols, p_fail, alpha, seed):
    """A split-conformal threshold on all evaluated negatives (the one to deploy), and its
    coverage checked honestly: calibrated on half the episodes, measured on the other half."""

    def negatives(sample):
        r = np.zeros(len(p_fail), bool)
        for e in sample:
            r[e.rows] = True
        r &= (cols["mask_bin"] > 0) & (cols["label_bin"] >= 0.5)
        return p_fail[r]

    out = {"alpha": alpha, "threshold": M.conformal_threshold(negatives(eps), alpha)}
    if len(eps) >= 2:
        order = np.random.default_rng(seed).permutation(len(eps))
        half = len(eps) // 2
        cal = [eps[i] for i in order[:half]]
        test = [eps[i] for i in order[half:]]
        t_cal = M.conformal_threshold(negatives(cal), alpha)
        neg = negatives(test)
        out.update({
            "holdout_threshold": t_cal,
            "holdout_fpr": float(np.mean(neg >= t_cal)) if len(neg) else math.nan,
            "holdout_calibration_episodes": len(cal), "holdout_test_episodes": len(test),
        })  # fmt: skip
    return out


# ------------------------------------------------------------------------------ vf eval


def run_inputs(run: RunInfo, store_url=None, annotation_dirs=None, task_file=None):
    """(store, stages, annotations) of a run: its own store and task unless given others."""
    from vfjax.data import store_annotations
    from vfjax.formats.stages import get_task, load_task
    from vfjax.formats.store import open_store

    url = store_url or run.store_url
    if url is None:
        raise ValueError(f"{run.run_dir}: assets.json names no feature store; pass --store")
    fs = open_store(url)
    for key, want in (("n_views", run.cfg.model.n_views), ("view_dim", run.cfg.model.view_dim)):
        if getattr(fs, key) != want:
            raise ValueError(f"{url}: {key} is {getattr(fs, key)}, the run was trained on {want}")
    stages = (
        load_task(task_file) if task_file else get_task(run.assets.get("task") or run.cfg.data.task)
    )
    dirs = annotation_dirs or run.assets.get("annotations")
    anns, _ = store_annotations(fs, stages, dirs)
    return fs, stages, anns


def same_store(a: str | None, b: str | None) -> bool:
    """Whether two store URLs (paths or file:// URLs) name the same store."""
    if a is None or b is None:
        return a == b

    def norm(u: str) -> str:
        u = str(u).removeprefix("file://")
        return str(Path(u).resolve()) if "://" not in u else u.rstrip("/")

    return norm(a) == norm(b)


def evaluate_run(
    run_dir: Path,
    *,
    store_url: str | None = None,
    annotation_dirs=None,
    task_file=None,
    out: Path | None = None,
    fpr: float = 0.05,
    sustain: int = 2,
    window_s: float = 10.0,
    n_boot: int = 1000,
) -> tuple[dict[str, Any], Path]:
    """`vf eval` on one run: `out` (default RUN/eval) gets metrics.json, predictions.parquet,
    report.md and its PNGs. Returns (metrics, report path)."""
    from vfjax.report import write_report

    run = load_run(run_dir)
    fs, stages, anns = run_inputs(run, store_url, annotation_dirs, task_file)
    other = store_url is not None and not same_store(store_url, run.store_url)
    pred = predict(run, fs, anns, stages.n_stages, other_store=other)
    metrics = evaluate(pred, fpr=fpr, sustain=sustain, window_s=window_s, n_boot=n_boot)
    metrics["split_source"] = (
        "every labelled episode of a store the run was not trained on" if other
        else "the run's own validation episodes, never trained on"
    )  # fmt: skip
    metrics["run"] = str(run.run_dir)
    metrics["store"] = str(store_url or run.store_url)
    metrics["config"] = run.cfg.name
    metrics["members_hparams"] = run.assets.get("members", [])
    out = Path(out) if out is not None else run.run_dir / "eval"
    out.mkdir(parents=True, exist_ok=True)
    write_predictions(pred, out / "predictions.parquet")
    _write_json(out / "metrics.json", metrics)
    varied = varied_hparams(metrics["members_hparams"])
    if varied - {"seed"}:
        # Members that differ in more than their seed (a label-shape sweep, a grid): their mean
        # is no ensemble anyone would deploy, so each member gets its own report.
        from vfjax.report import write_members_index

        reports = []
        for m in range(pred.member_v_mc.shape[0]):
            sub = out / f"member-{m}"
            mm = evaluate(members_subset(pred, [m]), fpr=fpr, sustain=sustain,
                          window_s=window_s, n_boot=n_boot)  # fmt: skip
            mm["members_hparams"] = [metrics["members_hparams"][m]]
            _write_json(sub / "metrics.json", mm)
            hp = metrics["members_hparams"][m]
            title = f"ValueFormer evaluation: member {m} (" + ", ".join(
                f"{k} {hparam_text(k, hp[k])}" for k in sorted(varied)) + ")"  # fmt: skip
            reports.append(write_report(sub, pred_member(pred, m), mm, run_dir=run.run_dir,
                                        title=title))  # fmt: skip
        return metrics, write_members_index(out, metrics, sorted(varied), reports)
    report = write_report(out, pred, metrics, run_dir=run.run_dir)
    return metrics, report


def hparam_text(name: str, value) -> str:
    """A member's hyperparameter as a reader wants it (label shapes by name)."""
    if name == "label_shape":
        from vfjax.config import SHAPE_NAMES

        return SHAPE_NAMES[int(value)]
    return str(value)


def varied_hparams(members: list[dict[str, Any]]) -> set[str]:
    """The hyperparameters that differ between a run's members."""
    if len(members) < 2:
        return set()
    return {k for k in members[0] if any(m.get(k) != members[0][k] for m in members[1:])}


def pred_member(pred: Predictions, m: int) -> Predictions:
    return members_subset(pred, [m])


def _write_json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2) + "\n")
    tmp.replace(path)


def is_sweep(path: Path) -> bool:
    return (Path(path) / "sweep.json").is_file()


def evaluate_sweep(sweep_dir: Path, *, n_boot: int = 200, **kwargs) -> tuple[list[dict], Path]:
    """`vf eval` on a sweep directory: every run evaluated (its own eval/), then one table of
    members and the sweep scatter in SWEEP/eval/. Returns (rows, report path)."""
    from vfjax.report import write_sweep_report

    sweep_dir = Path(sweep_dir).absolute()
    runs = sorted(p.parent for p in sweep_dir.glob("*/chunk-*/config.json"))
    if not runs:
        raise ValueError(f"{sweep_dir}: a sweep directory with no runs in it")
    import csv

    path = sweep_dir / "results.csv"
    try:
        with path.open() as f:
            results = {
                (r["group"], Path(r["run"]).name, int(r["slot"])): r for r in csv.DictReader(f)
            }
    except FileNotFoundError:
        raise ValueError(f"{path}: missing; has the sweep finished its first epoch?") from None
    except (KeyError, ValueError) as e:
        raise ValueError(f"{path}: not a vf sweep results table ({e!r})") from None
    rows = []
    for run_dir in runs:
        metrics, _ = evaluate_run(run_dir, n_boot=n_boot, **kwargs)
        group = run_dir.parent.name
        for m in metrics["members"]:
            hp = metrics["members_hparams"][m["member"]] if metrics["members_hparams"] else {}
            res = results.get((group, run_dir.name, m["member"]), {})
            rows.append({
                "group": group, "run": str(run_dir), "slot": m["member"],
                "member": res.get("member", m["member"]),
                "shape": res.get("shape", ""), "seed": hp.get("seed"),
                "best_epoch": res.get("best_epoch"),
                "val_mse_own_target": float(res["best_val_mse"]) if res else None,
                **{k: v for k, v in m.items() if k != "member"},
                "ensemble_of_run": False,
            })  # fmt: skip
        if metrics["n_members"] > 1 and not varied_hparams(metrics["members_hparams"]) - {
            "seed"
        }:  # an ensemble of seeds, nothing else varied
            v, d = metrics["value"], metrics["detection"]
            rows.append({
                "group": group, "run": str(run_dir), "slot": "ensemble", "member": "ensemble",
                "shape": "", "seed": "all", "best_epoch": "", "val_mse_own_target": "",
                "mse": v["mse"], "mae": v["mae"], "delta_v": v["delta_v"],
                "mean_v_success": v["mean_v_success"], "mean_v_fail": v["mean_v_fail"],
                "rollout_mae": v["rollout_mae"],
                "auroc": d["auroc"], "average_precision": d["average_precision"],
                "ensemble_of_run": True,
            })  # fmt: skip
    report = write_sweep_report(sweep_dir / "eval", sweep_dir, rows)
    return rows, report
