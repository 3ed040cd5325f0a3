"""From a corpus of episodes (feature-store rows + annotations) to arrays held on the device.

A `Corpus` is what the feature store holds, in host memory: one row per sample, rows of an
episode contiguous, plus an episode table. `build_train_data` adds what training needs and moves
it to the device once: the label inputs of every episode padded to one length (so labels are
recomputed on the device for any swept label setting), each row's episode and position, the
sampler's groups, and the by-episode train/validation split.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from vfjax import labels as L
from vfjax.config import Config
from vfjax.model import time_features
from vfjax.ops import matmul_of

# The paper's four sampler groups; hil rollouts are rollouts (their takeovers are capped apart).
GROUPS = ("expert-success", "expert-fail", "rollout-success", "rollout-fail")
# Validation runs in chunks of this many windows (the validation rows are padded to a multiple).
EVAL_CHUNK = 256


@dataclass(frozen=True)
class EpisodeRecord:
    """One row of the episode table."""

    episode: int  # episode id, unique within the corpus
    source: str  # expert | rollout | hil
    first_row: int
    n_rows: int
    duration_s: float


@dataclass(frozen=True)
class Corpus:
    features: np.ndarray  # [n, n_views * view_dim]
    state: np.ndarray  # [n, state_dim]
    timestamp: np.ndarray  # [n] seconds from the episode start
    takeover: np.ndarray  # [n] bool
    episodes: tuple[EpisodeRecord, ...]

    def __post_init__(self):
        n = len(self.features)
        for name in ("state", "timestamp", "takeover"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"corpus: {name} has {len(getattr(self, name))} rows, not {n}")
        row = 0
        for ep in self.episodes:
            if ep.first_row != row or ep.n_rows < 1:
                raise ValueError(
                    f"corpus: episode {ep.episode} rows [{ep.first_row}, +{ep.n_rows}) are not "
                    f"contiguous after row {row}"
                )
            row += ep.n_rows
        if row != n:
            raise ValueError(f"corpus: the episode table covers {row} rows, the arrays {n}")


def _feature_array(x) -> np.ndarray:
    """Features in their stored precision if it is float16 or float32, else float32."""
    x = np.asarray(x)
    return x if x.dtype in (np.float16, np.float32) else x.astype(np.float32)


def features_for(x: jax.Array, model_cfg) -> jax.Array:
    """Gathered features in the precision the model's first matmul takes: bfloat16 for
    bf16 matmuls (`model.matmul`, auto resolved: what its matmul would round them to anyway),
    else float32 (exact from float16)."""
    bf16 = matmul_of(model_cfg.matmul) == "bfloat16"
    return x.astype(jnp.bfloat16 if bf16 else jnp.float32)


@flax.struct.dataclass
class TrainData:
    """Everything the jitted epoch reads, on the device; never vmapped over sweep members."""

    features: jax.Array  # [n, F], float16 or float32 as stored
    state: jax.Array  # [n, Q]
    time: jax.Array  # [n, T] time features
    first_row: jax.Array  # [n] int32: first row of the row's episode (window left-padding)
    last_row: jax.Array  # [n] int32: last row of the row's episode
    row_episode: jax.Array  # [n] int32: index into `episodes`
    row_k: jax.Array  # [n] int32: sample index within its episode
    group: jax.Array  # [n] int32: sampler group (index into GROUPS)
    takeover: jax.Array  # [n] bool
    is_train: jax.Array  # [n] bool
    val_rows: jax.Array  # [n_val_padded] int32: validation rows, padded with row 0
    val_valid: jax.Array  # [n_val_padded] bool
    episodes: L.EpisodeInputs  # [E, L] label inputs


@dataclass(frozen=True)
class Split:
    train: tuple[int, ...]  # episode ids
    val: tuple[int, ...]
    left_out: tuple[int, ...]  # outcome unknown (or otherwise unusable), reported


def split_episodes(
    episode_ids: Sequence[int], val_fraction: float, seed: int, val_episodes: Sequence[int] = ()
) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """A seeded by-episode split; `val_episodes` names the validation set instead when given."""
    ids = sorted(episode_ids)
    if val_episodes:
        missing = sorted(set(val_episodes) - set(ids))
        if missing:
            raise ValueError(f"validation episodes {missing} are not usable training episodes")
        val = tuple(sorted(val_episodes))
    else:
        rng = np.random.default_rng(seed)
        n_val = max(1, round(val_fraction * len(ids))) if len(ids) > 1 else 0
        val = tuple(sorted(int(i) for i in rng.permutation(ids)[:n_val]))
    train = tuple(i for i in ids if i not in set(val))
    if not train:
        raise ValueError("no training episodes left after the validation split")
    return train, val


def build_train_data(
    corpus: Corpus,
    annotations: Mapping[int, object],
    cfg: Config,
    n_stages: int,
    *,
    val_episodes: Sequence[int] = (),
) -> tuple[TrainData, Split]:
    """Device arrays for training; `annotations` maps episode id to an `EpisodeAnnotation`.

    Episodes without an annotation (outcome unknown) are left out of training and validation.
    """
    usable = [ep for ep in corpus.episodes if ep.episode in annotations]
    left_out = tuple(ep.episode for ep in corpus.episodes if ep.episode not in annotations)
    if not usable:
        raise ValueError("no episode of the corpus has a known outcome")
    train_ids, val_ids = split_episodes(
        [ep.episode for ep in usable], cfg.train.val_fraction, cfg.train.seed, val_episodes
    )
    length = max(ep.n_rows for ep in usable)
    n = len(corpus.features)
    row_episode = np.zeros(n, np.int32)
    row_k = np.zeros(n, np.int32)
    first_row = np.zeros(n, np.int32)
    last_row = np.zeros(n, np.int32)
    group = np.zeros(n, np.int32)
    is_train = np.zeros(n, bool)
    is_val = np.zeros(n, bool)
    duration = np.zeros(n, np.float32)
    inputs, train_set, val_set = [], set(train_ids), set(val_ids)
    for ep in corpus.episodes:
        rows = slice(ep.first_row, ep.first_row + ep.n_rows)
        first_row[rows] = ep.first_row
        last_row[rows] = ep.first_row + ep.n_rows - 1
        row_k[rows] = np.arange(ep.n_rows)
        duration[rows] = ep.duration_s
        if ep.episode not in annotations:
            continue
        ann = annotations[ep.episode]
        row_episode[rows] = len(inputs)
        inputs.append(
            L.inputs_from_annotation(
                ann,
                corpus.timestamp[rows],
                n_stages,
                takeover=corpus.takeover[rows],
                duration=ep.duration_s,
                length=length,
            )
        )
        group[rows] = GROUPS.index(sampler_group(ep.source, ann.outcome))
        is_train[rows] = ep.episode in train_set
        is_val[rows] = ep.episode in val_set
    val = np.flatnonzero(is_val).astype(np.int32)
    padded = max(EVAL_CHUNK, -(-len(val) // EVAL_CHUNK) * EVAL_CHUNK)
    val_rows = np.zeros(padded, np.int32)
    val_rows[: len(val)] = val
    val_valid = np.arange(padded) < len(val)
    data = TrainData(
        # As stored (float16 by default): half the device memory and half the bytes each
        # step's gather moves; `features_for` widens a gathered batch exactly.
        features=jnp.asarray(_feature_array(corpus.features)),
        state=jnp.asarray(corpus.state, jnp.float32),
        time=time_features(corpus.timestamp, duration, cfg.model),
        first_row=jnp.asarray(first_row),
        last_row=jnp.asarray(last_row),
        row_episode=jnp.asarray(row_episode),
        row_k=jnp.asarray(row_k),
        group=jnp.asarray(group),
        takeover=jnp.asarray(corpus.takeover, bool),
        is_train=jnp.asarray(is_train),
        val_rows=jnp.asarray(val_rows),
        val_valid=jnp.asarray(val_valid),
        episodes=jax.tree.map(jnp.asarray, L.stack(inputs)),
    )
    return data, Split(train=train_ids, val=val_ids, left_out=left_out)


def row_labels(data: TrainData, params: L.LabelParams) -> L.Labels:
    """Per-row labels `[n]` for one set of (traced) label parameters."""
    per_episode = L.batch_labels(data.episodes, params)  # [E, L]
    return jax.tree.map(lambda x: x[data.row_episode, data.row_k], per_episode)


def n_train_rows(data: TrainData) -> int:
    return int(np.asarray(data.is_train).sum())


def sampler_group(source: str, outcome: str) -> str:
    """The sampler group of an episode (paper: expert demonstrations, rollout successes and
    rollout failures; HIL episodes are rollouts): `GROUPS`' name for (source, outcome)."""
    kind = "expert" if source == "expert" else "rollout"
    return f"{kind}-{'fail' if outcome == 'failure' else 'success'}"


def describe_groups(corpus: Corpus, annotations: Mapping[int, object]) -> str:
    """One line: the episodes of each non-empty sampler group (each gets an equal share of the
    sampling mass), so that a store whose sources all read `rollout` shows it."""
    counts = dict.fromkeys(GROUPS, 0)
    for ep in corpus.episodes:
        if ep.episode in annotations:
            counts[sampler_group(ep.source, annotations[ep.episode].outcome)] += 1
    said = ", ".join(f"{g} {n}" for g, n in counts.items() if n)
    return f"sampler groups (annotated episodes; each an equal share of the sampling mass): {said}"


def describe_supervision(cfg: Config, corpus: Corpus, annotations: Mapping[int, object]) -> str:
    """One line on what the run learns from: the `V_bin` route and whether the dataset's mistake
    intervals and takeover flags are used, with how many of each the data holds (so that a flag
    left unused is said, not silent)."""
    lab = cfg.labels
    annotated = [ep for ep in corpus.episodes if ep.episode in annotations]
    with_intervals = sum(
        bool(getattr(annotations[ep.episode], "intervals", ())) for ep in annotated
    )
    flagged = [
        int(corpus.takeover[ep.first_row : ep.first_row + ep.n_rows].sum()) for ep in annotated
    ]
    frames, episodes = sum(flagged), sum(f > 0 for f in flagged)
    mc_learnt = cfg.train.mc_weight > 0.0
    if lab.vbin_route == "intervals":
        route = (
            f"V_bin from mistake intervals ({with_intervals} episodes have some; the others "
            "by their single point)" + (", V_mc dipped by the intervals' severity" * mc_learnt)
        )
    else:
        route = "V_bin from the single-point t_fail" + (
            f" (the mistake intervals of {with_intervals} episodes are not used: "
            "labels.vbin_route=intervals uses them)"
            if with_intervals
            else ""
        )
    if lab.bin_target == "episode":
        route = (
            "the second head learns each episode's outcome at every frame (labels.bin_target="
            "episode, the single-head recipe's auxiliary classifier)"
            + ("; V_mc dipped by the mistake intervals' severity"
               if lab.vbin_route == "intervals" and mc_learnt else "")
        )  # fmt: skip
    share = cfg.train.takeover_share
    if lab.use_takeovers:
        mass = (
            f"their episodes given {share:.0%} of the sampling mass"
            if cfg.train.takeover_share_of == "hil-episodes"
            else f"takeover frames' sampling mass capped at {share:.0%}"
        )
        took = (
            f"takeovers used: {frames} flagged frames in {episodes} episodes (lead "
            f"{lab.lead_s:g} s, run-up {lab.ambiguous_s:g} s masked, V_mc weight "
            f"{lab.takeover_weight:g}, {mass})"
        )
    elif frames:
        took = (
            f"takeovers not used: the data flags {frames} frames in {episodes} episodes "
            "(labels.use_takeovers=true or --config paper-hil learns from them)"
        )
    else:
        took = "takeovers not used (the data flags none)"
    mc = (
        f"V_mc {lab.shape}"
        if mc_learnt
        else "V_mc not learnt (train.mc_weight=0, the binary-only ablation: read p_fail only; "
        f"checkpoints kept by {cfg.train.select_on})"
    )
    return f"supervision: {mc}; {route}; {took}"


def describe(split: Split) -> str:
    return f"{len(split.train)} training episodes, {len(split.val)} validation episodes" + (
        f", {len(split.left_out)} left out (outcome unknown)" if split.left_out else ""
    )


# ------------------------------------------------------------------- from a feature store


def load_corpus(store, arrays: dict[str, np.ndarray] | None = None) -> Corpus:
    """A `vfjax.formats.store.FeatureStore` read into host memory as a `Corpus` (`arrays`: the store's
    arrays when the caller has loaded them already)."""
    arrays = store.load() if arrays is None else arrays
    ep = store.episodes
    records = tuple(
        EpisodeRecord(
            episode=int(ep["episode"][i]),
            source=str(ep["source"][i]),
            first_row=int(ep["first_row"][i]),
            n_rows=int(ep["n_rows"][i]),
            duration_s=float(ep["duration_s"][i]),
        )
        for i in range(store.n_episodes)
    )
    takeover = arrays.get("intervention", np.zeros(store.n_rows, np.uint8)).astype(bool)
    return Corpus(
        features=_feature_array(arrays["features"]),
        state=np.asarray(arrays["state"], np.float32),
        timestamp=np.asarray(arrays["timestamp"], np.float32),
        takeover=takeover,
        episodes=records,
    )


def store_annotations(store, task, annotation_dirs: Sequence | None = None):
    """Each store episode's annotation, from the tables beside each source dataset.

    `annotation_dirs[d]` is dataset d's annotation directory (default `ROOT/annotations`; a
    missing directory means no tables, so outcomes come from the dataset and its source tag).
    Returns `({store episode: EpisodeAnnotation}, [store episodes of unknown outcome])`; raises
    `AnnotationError` naming file, line and problem for any bad row.
    """
    from pathlib import Path

    from vfjax.formats.annotations import EpisodeInfo, read_annotations

    sources = store.meta["sources"]
    if annotation_dirs is not None and len(annotation_dirs) != len(sources):
        raise ValueError(
            f"{len(annotation_dirs)} annotation directories for {len(sources)} source datasets"
        )
    ep = store.episodes
    found, unknown = {}, []
    for d, src in enumerate(sources):
        directory = (
            Path(annotation_dirs[d]) if annotation_dirs else Path(src["root"]) / "annotations"
        )
        rows = np.flatnonzero(ep["dataset"] == d)
        infos = {
            int(ep["episode_index"][i]): EpisodeInfo(
                episode=int(ep["episode_index"][i]),
                duration_s=float(ep["duration_s"][i]),
                outcome=ep["outcome"][i],
                source=str(ep["source"][i]),
            )
            for i in rows
        }
        to_store = {int(ep["episode_index"][i]): int(ep["episode"][i]) for i in rows}
        result = read_annotations(directory, infos, task)
        found.update({to_store[k]: a for k, a in result.episodes.items()})
        unknown.extend(to_store[k] for k in result.unknown)
    return found, sorted(unknown)
