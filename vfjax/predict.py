"""Prediction: a run's members over every row of a feature store, and what evaluation needs to
know about each episode (its split, outcome, mistake segments, takeovers, signature).

`predict` restores a run's best parameters (every member) and scores every row of its feature
store with windows ending at that row, exactly as training and validation built them. With
several members (seeds of a sweep) the ensemble is the mean of the members' probabilities, as
the paper's deployed detector averages two seeds.

The records here (`EpisodeInfo`, `Predictions`) are numpy; jax is imported by `predict` itself,
so that evaluation (`vfjax.evaluate`) and the report (`vfjax.report`), which read them, load
without it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vfjax.config import Config
from vfjax.formats.annotations import takeover_segments
from vfjax.formats.predictions import PREDICTION_COLUMNS, write_predictions
from vfjax.rundir import RunInfo

# The paper's four canonical rollout curves, by the rule that assigns an episode to one.
SIGNATURE_RULES = {
    "clean-success": "a success with no mistake segment (no interval, no takeover)",
    "success-with-retry": "a success with at least one mistake segment it recovered from",
    "early-collapse": "a failure after at least one completed stage (the value rises, then drops)",
    "stuck-scratching": "a failure with no completed stage (the value should stay low)",
}
SIGNATURES = tuple(SIGNATURE_RULES)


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
        """Which of `SIGNATURES` the episode is (None when its outcome is unknown)."""
        if self.outcome == "success":
            return "success-with-retry" if self.has_mistakes else "clean-success"
        if self.outcome == "failure":
            return "early-collapse" if (self.stages_done or 0) >= 1 else "stuck-scratching"
        return None


@dataclass
class Predictions:
    """Per-row columns (`PREDICTION_COLUMNS`), each member's `v_mc` and `p_fail`, the episodes."""

    columns: dict[str, np.ndarray]
    member_v_mc: np.ndarray  # [M, n]
    member_p_fail: np.ndarray  # [M, n]
    episodes: list[EpisodeInfo]
    encoder: str
    sample_dt: float  # the store's stride in seconds

    def table(self) -> dict[str, np.ndarray]:
        """The predictions file's columns: an ensemble adds `v_mc_m{i}` and `p_fail_m{i}`."""
        out = dict(self.columns)
        if len(self.member_v_mc) > 1:
            for m in range(len(self.member_v_mc)):
                out[f"v_mc_m{m}"] = self.member_v_mc[m]
                out[f"p_fail_m{m}"] = self.member_p_fail[m]
        return out

    def write(self, path: str | Path) -> Path:
        """predictions.parquet (`vfjax.formats.predictions`), atomically."""
        return write_predictions(self.table(), path)


def members_subset(pred: Predictions, members: Sequence[int]) -> Predictions:
    """The predictions of an ensemble of some members only (means recomputed)."""
    idx = list(members)
    v_mc, p_fail = pred.member_v_mc[idx], pred.member_p_fail[idx]
    cols = dict(pred.columns, v_mc=v_mc.mean(0), p_fail=p_fail.mean(0), v_bin=1 - p_fail.mean(0))
    return Predictions(cols, v_mc, p_fail, pred.episodes, pred.encoder, pred.sample_dt)


def pred_member(pred: Predictions, m: int) -> Predictions:
    return members_subset(pred, [m])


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
    import jax

    from vfjax.data import features_for
    from vfjax.model import ValueFormer, inference_config
    from vfjax.ops import full_precision
    from vfjax.windows import window_rows

    model_cfg = inference_config(cfg.model)  # float32, as the served twin, whatever it trained in
    model = ValueFormer(model_cfg)
    S = cfg.model.seq_len

    @jax.jit
    def run(params_M, features, state, time, first_row, rows_C):
        def one(params):
            def step(_, r):
                win = window_rows(r, first_row[r], S)
                f = features_for(features[win], model_cfg)
                with full_precision():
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
    import jax
    import jax.numpy as jnp

    from vfjax.data import build_train_data, load_corpus, row_labels
    from vfjax.labels import LabelParams, Labels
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

    # The truth columns: the run's labels, with the second head's per-frame target even where the
    # run learnt the episode's outcome there (labels.bin_target=episode): detection is per frame.
    truth = LabelParams.from_config(cfg.labels, episode_bin=False)
    lab: Labels = jax.device_get(jax.jit(row_labels)(data, truth))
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
    p_fail_members = 1.0 - v_bin
    values = {
        "episode": np.asarray(ep_table["episode"])[ep_idx].astype(np.int64),
        "dataset": np.asarray(ep_table["dataset"])[ep_idx].astype(np.int64),
        "episode_index": np.asarray(ep_table["episode_index"])[ep_idx].astype(np.int64),
        "index": np.asarray(arrays["index"]).astype(np.int64),
        "frame_index": np.asarray(arrays["frame_index"]).astype(np.int64),
        "timestamp": corpus.timestamp.astype(np.float64),
        "source": np.asarray(ep_table["source"])[ep_idx].astype(str),
        "split": split_col.astype(str),
        "takeover": corpus.takeover.astype(bool),
        "v_mc": v_mc.mean(0).astype(np.float64),
        "p_fail": p_fail_members.mean(0).astype(np.float64),
        "v_bin": v_bin.mean(0).astype(np.float64),
        "label_mc": masked(lab.v_mc),
        "label_bin": masked(lab.v_bin),
        "weight_mc": masked(lab.weight),
        "mask_bin": masked(lab.bin_mask),
    }
    return Predictions(
        columns={c: values[c] for c in PREDICTION_COLUMNS},  # the file's order
        member_v_mc=v_mc.astype(np.float64),
        member_p_fail=p_fail_members.astype(np.float64),
        episodes=episodes,
        encoder=store.provenance(),
        sample_dt=float(store.meta["stride_s"]),
    )
