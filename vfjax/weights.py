"""Per-frame policy-training weights from the critic (the paper's Table V), and their sidecar.

The four schemes floor human-takeover frames at `takeover_weight` (9) and leave takeover-free
episodes at 1; they differ only on the autonomous frames of takeover episodes:

    iwr      1                                   the intervention flag alone, no critic
    vf-mask  1[V_bin >= threshold]               0 where the binary head flags a failing frame
    soft     floor + (1 - floor) V_bin           a smooth mask, no threshold cliff
    awr      clip(exp(A_t / beta), w_min, w_max) A_t = V_mc(t + H_A) - V_mc(t)

The scheme functions are pure and vectorised numpy over per-frame arrays. They take the frames
of one episode, or of many when `episode` (a per-frame episode id, contiguous per episode) is
given; horizons and the takeover-episode test never cross an episode boundary. `t + H_A` past an
episode's last frame is clamped to the last frame, so A_t -> 0 at the very end.

Policy training sees every frame at the dataset's rate, the critic answered every `stride_s`:
`hold` brings its outputs to every frame by a causal hold (the last answer at or before the frame,
what the critic running live at 2 Hz would have said). `join` matches a predictions table to a
dataset's frame table; `read_frame_table` and `read_predictions` read both with pyarrow alone.
This module imports no jax and no torch (numpy, pyarrow; matplotlib only inside `plot_schemes`).
"""

from __future__ import annotations

import difflib
import glob
import json
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from vfjax.formats.errors import VfError

SCHEMES = ("iwr", "vf-mask", "soft", "awr")
TAKEOVER_KEYS = ("intervention", "is_intervention")  # as in vfjax/formats/lerobot.py
FRAME_KEYS = ("index", "episode_index", "frame_index")  # how a LeRobot frame table is keyed
PREDICTION_COLUMNS = (
    "episode", "dataset", "episode_index", "index", "frame_index", "takeover", "v_mc", "v_bin",
)  # fmt: skip
SIDECAR_FORMAT = "vfjax-weights"
SIDECAR_VERSION = 1
METADATA_KEY = b"vfjax.weights"  # the summary, as JSON, in the sidecar's parquet metadata


class WeightsError(VfError):
    """Inputs that cannot be turned into weights; the message names the file, episode, problem."""


@dataclass(frozen=True)
class WeightParams:
    """A scheme and its parameters (the paper's values are the defaults)."""

    scheme: str = "awr"  # iwr, vf-mask, soft or awr
    takeover_weight: float = 9.0  # w on human-takeover frames, every scheme
    threshold: float = 0.5  # vf-mask: w = 0 where V_bin < threshold
    soft_floor: float = 0.1  # soft: w = floor + (1 - floor) V_bin
    horizon: int = 50  # awr: H_A, in frames of the dataset
    beta: float = 0.3  # awr: temperature beta_awr
    w_min: float = 0.1  # awr: clip range of exp(A / beta)
    w_max: float = 9.0
    # False (the paper): takeover-free episodes keep w = 1. True: the critic weight applies to
    # the autonomous frames of every episode.
    all_episodes: bool = False

    def __post_init__(self):
        if self.scheme not in SCHEMES:
            near = difflib.get_close_matches(self.scheme, SCHEMES, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ValueError(
                f"scheme must be one of {', '.join(SCHEMES)}, not {self.scheme!r}{hint}"
            )
        finite = {k: v for k, v in asdict(self).items() if isinstance(v, float)}
        for name, value in finite.items():
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value}")
        if self.takeover_weight < 0:
            raise ValueError(f"takeover_weight must be >= 0, got {self.takeover_weight}")
        if not 0.0 <= self.threshold <= 1.0:
            raise ValueError(f"threshold must be in [0, 1], got {self.threshold}")
        if not 0.0 <= self.soft_floor <= 1.0:
            raise ValueError(f"soft_floor must be in [0, 1], got {self.soft_floor}")
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int | np.integer):
            raise ValueError(f"horizon must be a whole number of frames, got {self.horizon!r}")
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1 frame, got {self.horizon}")
        if not self.beta > 0:
            raise ValueError(f"beta must be > 0, got {self.beta}")
        if not 0 <= self.w_min <= self.w_max:
            raise ValueError(f"w_min must be in [0, w_max = {self.w_max}], got {self.w_min}")


# ------------------------------------------------------------------------ per-frame signals


def _episode_ids(episode, n: int) -> np.ndarray:
    if episode is None:
        return np.zeros(n, np.int64)
    ep = np.asarray(episode)
    if ep.shape != (n,):
        raise ValueError(f"episode must have one id per frame ({n}), got shape {ep.shape}")
    if n and len(np.unique(ep)) != 1 + np.count_nonzero(ep[1:] != ep[:-1]):
        raise ValueError("each episode's frames must be contiguous")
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
        raise ValueError(f"takeover must be 1-D, got shape {flag.shape}")
    return flag.astype(bool)


def _signal(x, n: int, name: str) -> np.ndarray:
    v = np.asarray(x, dtype=np.float64)
    if v.shape != (n,):
        raise ValueError(f"{name} must have one value per frame ({n}), got shape {v.shape}")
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
        raise ValueError("need one value per sample and at least one sample")
    if np.any(np.diff(s) <= 0):
        raise ValueError("sample_frames must increase strictly")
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
        raise ValueError(f"v_mc must be 1-D, got shape {v.shape}")
    seg, starts = _segments(episode, len(v))
    last = starts[1:][seg] - 1
    return v[np.minimum(np.arange(len(v)) + int(horizon), last)] - v


def _apply(flag: np.ndarray, w_auto: np.ndarray, params: WeightParams, episode) -> np.ndarray:
    """takeover_weight on takeover frames, w_auto on the autonomous frames the scheme acts on
    (those of takeover episodes, or all with `all_episodes`), 1 elsewhere."""
    acts = (np.ones_like(flag) if params.all_episodes else takeover_episode(flag, episode)) & ~flag
    w = np.ones(len(flag), np.float64)
    w[acts] = w_auto[acts]
    w[flag] = params.takeover_weight
    return w


def _params(params: WeightParams | None, scheme: str) -> WeightParams:
    from dataclasses import replace

    return replace(params or WeightParams(), scheme=scheme)


def iwr(takeover, params: WeightParams | None = None, episode=None) -> np.ndarray:
    """IWR, the flag-only control: takeover_weight on takeover frames, 1 everywhere else."""
    p = _params(params, "iwr")
    flag = _flag(takeover)
    return _apply(flag, np.ones(len(flag)), p, episode)


def vf_mask(takeover, v_bin, params: WeightParams | None = None, episode=None) -> np.ndarray:
    """vf-mask: w = 0 on autonomous frames of takeover episodes where V_bin < threshold."""
    p = _params(params, "vf-mask")
    flag = _flag(takeover)
    vb = _signal(v_bin, len(flag), "v_bin")
    return _apply(flag, (vb >= p.threshold).astype(np.float64), p, episode)


def soft(takeover, v_bin, params: WeightParams | None = None, episode=None) -> np.ndarray:
    """soft: w = floor + (1 - floor) V_bin on autonomous frames of takeover episodes."""
    p = _params(params, "soft")
    flag = _flag(takeover)
    vb = _signal(v_bin, len(flag), "v_bin")
    return _apply(flag, p.soft_floor + (1.0 - p.soft_floor) * vb, p, episode)


def awr(takeover, v_mc, params: WeightParams | None = None, episode=None) -> np.ndarray:
    """awr: w = clip(exp(A_t / beta), w_min, w_max) on autonomous frames of takeover episodes."""
    p = _params(params, "awr")
    flag = _flag(takeover)
    a = advantage(_signal(v_mc, len(flag), "v_mc"), p.horizon, episode)
    return _apply(flag, np.clip(np.exp(a / p.beta), p.w_min, p.w_max), p, episode)


def weights(takeover, v_mc, v_bin, params: WeightParams, episode=None) -> np.ndarray:
    """The weight of params.scheme, per frame."""
    if params.scheme == "iwr":
        return iwr(takeover, params, episode)
    if params.scheme == "vf-mask":
        return vf_mask(takeover, v_bin, params, episode)
    if params.scheme == "soft":
        return soft(takeover, v_bin, params, episode)
    return awr(takeover, v_mc, params, episode)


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


# ------------------------------------------------------------------------------ reading


def read_frame_table(dataset_root: str | Path) -> dict[str, Any]:
    """A LeRobot dataset's frame table (v2.0, v2.1, v3.0) from its parquet files, pyarrow only.

    Returns `index`, `episode_index`, `frame_index` (int64), `timestamp` (float64), `takeover`
    (bool; all False where the dataset has no `intervention` / `is_intervention` column), sorted
    by (episode_index, frame_index), plus `fps` and `takeover_key` (None without a flag).
    """
    root = Path(dataset_root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise WeightsError(f"dataset {root}: not a LeRobot dataset (meta/info.json is missing)")
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
        fps = float(info["fps"])
        features = info.get("features", {})
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise WeightsError(f"dataset {root}: meta/info.json has no fps ({e!r})") from e
    files = sorted(
        Path(p) for p in glob.glob(str(root / "data" / "**" / "*.parquet"), recursive=True)
    )
    if not files:
        raise WeightsError(f"dataset {root}: no frame tables (data/**/*.parquet)")
    key = next((k for k in TAKEOVER_KEYS if k in features), None)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in (*FRAME_KEYS, "timestamp", "takeover")}
    for path in files:
        try:
            names = pq.read_schema(path).names
            needed = [*FRAME_KEYS, "timestamp"] + ([key] if key is not None else [])
            missing = [c for c in needed if c not in names]
            if missing:
                raise WeightsError(
                    f"dataset {root}: {path.relative_to(root)} lacks column(s) {', '.join(missing)}"
                )
            table = pq.read_table(path, columns=needed)
        except (pa.ArrowException, OSError) as e:
            raise WeightsError(f"dataset {root}: cannot read {path.relative_to(root)} ({e})") from e
        for k in FRAME_KEYS:
            parts[k].append(table[k].to_numpy().astype(np.int64))
        parts["timestamp"].append(table["timestamp"].to_numpy().astype(np.float64))
        if key is not None:
            parts["takeover"].append(_bool_column(table[key]))
        else:
            parts["takeover"].append(np.zeros(len(table), bool))
    out = {k: np.concatenate(v) for k, v in parts.items()}
    if not len(out["index"]):
        raise WeightsError(f"dataset {root}: the frame tables hold no frames")
    order = np.lexsort((out["frame_index"], out["episode_index"]))
    out = {k: v[order] for k, v in out.items()}
    _check_frames(root, out)
    return {**out, "fps": fps, "takeover_key": key}


def _bool_column(column: pa.ChunkedArray) -> np.ndarray:
    array = column.combine_chunks()
    if pa.types.is_fixed_size_list(array.type) or pa.types.is_list(array.type):
        array = array.flatten()
    values = np.asarray(array.to_numpy(zero_copy_only=False), dtype=np.float64)
    return values.reshape(len(column), -1)[:, 0] > 0.5


def _check_frames(root: Path, t: dict[str, np.ndarray]) -> None:
    if len(np.unique(t["index"])) != len(t["index"]):
        raise WeightsError(f"dataset {root}: the frame tables repeat an index")
    ep, fi = t["episode_index"], t["frame_index"]
    seg, starts = _segments(ep, len(ep))
    expected = np.arange(len(ep)) - starts[:-1][seg]
    bad = np.flatnonzero(fi != expected)
    if bad.size:
        raise WeightsError(
            f"dataset {root}, episode {ep[bad[0]]}: frame_index is not 0, 1, ..., n-1"
        )


def read_predictions(path: str | Path) -> dict[str, np.ndarray]:
    """The columns of an evaluation predictions parquet that weights need, as numpy arrays."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"{path}: no predictions file (run `vf eval` first)")
    try:
        names = pq.read_schema(path).names
        missing = [c for c in PREDICTION_COLUMNS if c not in names]
        if missing:
            raise WeightsError(f"{path}: lacks column(s) {', '.join(missing)}")
        table = pq.read_table(path, columns=list(PREDICTION_COLUMNS))
    except (pa.ArrowException, OSError) as e:
        raise WeightsError(f"{path}: cannot read ({e})") from e
    out = {}
    for c in PREDICTION_COLUMNS:
        col = table[c]
        if c == "takeover":
            out[c] = np.asarray(col.to_numpy(zero_copy_only=False)).astype(bool)
        elif c in ("v_mc", "v_bin"):
            out[c] = col.to_numpy(zero_copy_only=False).astype(np.float64)
        else:
            out[c] = col.to_numpy().astype(np.int64)
    return out


def resolve_dataset(preds: dict[str, np.ndarray], dataset_root: Path, run_dir: Path | None) -> int:
    """Which of the store's datasets DATASET is: the only one in the predictions, or the one
    whose root the run's store header (RUN/assets.json, or the store's meta.json) names."""
    ids = sorted(set(preds["dataset"].tolist()))
    if len(ids) == 1:
        return ids[0]
    target = Path(dataset_root).resolve()
    for sources in _store_sources(run_dir):
        for i, s in enumerate(sources):
            root = s.get("root") if isinstance(s, dict) else None
            if root and Path(root).expanduser().resolve() == target:
                return i
    raise WeightsError(
        f"the predictions hold datasets {', '.join(map(str, ids))} and the run's store header "
        f"does not name {dataset_root}; pass --dataset-index (the store's source order)"
    )


def _store_sources(run_dir: Path | None):
    if run_dir is None or not (run_dir / "assets.json").is_file():
        return
    try:
        store = json.loads((run_dir / "assets.json").read_text()).get("store", {})
    except (json.JSONDecodeError, AttributeError):
        return
    meta = store.get("meta")
    if meta is None and store.get("url") and os.path.isfile(Path(store["url"]) / "meta.json"):
        try:
            meta = json.loads((Path(store["url"]) / "meta.json").read_text())
        except json.JSONDecodeError:
            meta = None
    if isinstance(meta, dict) and isinstance(meta.get("sources"), list):
        yield meta["sources"]


# ------------------------------------------------------------------------------ joining


@dataclass
class Joined:
    """A dataset's frames with the critic's outputs held onto them."""

    frames: dict[str, np.ndarray]  # read_frame_table's arrays, sorted by (episode_index, frame)
    v_mc: np.ndarray  # per frame, NaN on frames of episodes without predictions
    v_bin: np.ndarray
    covered: np.ndarray  # per frame: its episode has predictions
    missing: list[int]  # episode_index values without predictions


def join(frames: dict[str, Any], preds: dict[str, np.ndarray], dataset: int, where: str) -> Joined:
    """Hold the predictions of store dataset `dataset` onto every frame of the frame table.

    Every prediction row must be a frame of the dataset (by `index`, with the same
    episode_index and frame_index) with the same takeover flag; `where` names the predictions
    file in errors.
    """
    sel = preds["dataset"] == dataset
    p = {k: v[sel] for k, v in preds.items()}
    if not sel.any():
        raise WeightsError(f"{where}: no rows of dataset {dataset}")
    n = len(frames["index"])
    by_index = np.argsort(frames["index"], kind="stable")
    pos = np.searchsorted(frames["index"], p["index"], sorter=by_index)
    pos = by_index[np.minimum(pos, n - 1)]
    found = frames["index"][pos] == p["index"]
    same = found & (frames["episode_index"][pos] == p["episode_index"])
    same &= frames["frame_index"][pos] == p["frame_index"]
    if not same.all():
        k = int(np.flatnonzero(~same)[0])
        what = "no such index" if not found[k] else "another episode_index / frame_index"
        raise WeightsError(
            f"{where}: episode {p['episode_index'][k]} frame {p['frame_index'][k]} (index "
            f"{p['index'][k]}) does not match the dataset's frames ({what}); is this the dataset "
            "the store was extracted from?"
        )
    order = np.argsort(pos, kind="stable")
    pos, p = pos[order], {k: v[order] for k, v in p.items()}
    if np.any(np.diff(pos) == 0):
        k = int(np.flatnonzero(np.diff(pos) == 0)[0])
        raise WeightsError(
            f"{where}: episode {p['episode_index'][k]} repeats index {p['index'][k]}"
        )
    bad = ~np.isfinite(p["v_mc"]) | ~np.isfinite(p["v_bin"])
    if bad.any():
        raise WeightsError(
            f"{where}: episode {p['episode_index'][np.flatnonzero(bad)[0]]} has a non-finite v_mc or v_bin"
        )
    flip = p["takeover"] != frames["takeover"][pos]
    if flip.any():
        k = int(np.flatnonzero(flip)[0])
        raise WeightsError(
            f"{where}: episode {p['episode_index'][k]} frame {p['frame_index'][k]}: the takeover "
            "flag differs from the dataset's"
        )
    # Causal hold, vectorised over episodes: the last sample at or before the frame in its own
    # episode, else (frames before the first sample) the episode's first sample.
    ep = frames["episode_index"]
    m = len(pos)
    k = np.searchsorted(pos, np.arange(n), side="right") - 1
    before = (k >= 0) & (p["episode_index"][np.clip(k, 0, m - 1)] == ep)
    after = ~before & (k + 1 < m) & (p["episode_index"][np.clip(k + 1, 0, m - 1)] == ep)
    src = np.where(before, k, k + 1).clip(0, m - 1)
    covered = before | after
    v_mc = np.where(covered, p["v_mc"][src], np.nan)
    v_bin = np.where(covered, p["v_bin"][src], np.nan)
    missing = sorted(set(ep[~covered].tolist()))
    return Joined(frames, v_mc, v_bin, covered, missing)


@dataclass
class Sidecar:
    table: pa.Table
    summary: dict[str, Any]


def build_sidecar(joined: Joined, params: WeightParams, fill: bool = False) -> Sidecar:
    """The sidecar table (one row per dataset frame) and its summary.

    Episodes without predictions are an error naming them, unless `fill`: they get the
    critic-free IWR weight (1, takeover_weight on takeover frames) and NaN values.
    """
    f = joined.frames
    if joined.missing and not fill:
        shown = ", ".join(map(str, joined.missing[:20])) + (
            " ..." if len(joined.missing) > 20 else ""
        )
        raise WeightsError(
            f"{len(joined.missing)} episode(s) of the dataset have no predictions: {shown} "
            "(pass --fill to give them the critic-free IWR weight)"
        )
    ep, flag, cov = f["episode_index"], f["takeover"], joined.covered
    w = np.empty(len(ep), np.float64)
    a = np.full(len(ep), np.nan)
    w[cov] = weights(flag[cov], joined.v_mc[cov], joined.v_bin[cov], params, ep[cov])
    a[cov] = advantage(joined.v_mc[cov], params.horizon, ep[cov])
    w[~cov] = np.where(flag[~cov], params.takeover_weight, 1.0)
    summary = {
        "format": SIDECAR_FORMAT,
        "format_version": SIDECAR_VERSION,
        **summarize(w, flag, params, ep, scored=cov),
        "hold": "causal",
        "n_filled_episodes": len(joined.missing),
        "filled_episodes": joined.missing,
        "fps": f.get("fps"),
        "takeover_key": f.get("takeover_key"),
    }
    table = pa.table(
        {
            "index": pa.array(f["index"], pa.int64()),
            "episode_index": pa.array(ep, pa.int64()),
            "frame_index": pa.array(f["frame_index"], pa.int64()),
            "timestamp": pa.array(f["timestamp"], pa.float32()),
            "takeover": pa.array(flag, pa.bool_()),
            "v_mc": pa.array(joined.v_mc, pa.float32()),
            "p_fail": pa.array(1.0 - joined.v_bin, pa.float32()),
            "advantage": pa.array(a, pa.float32()),
            "weight": pa.array(w, pa.float32()),
        }
    )
    return Sidecar(table, summary)


def summary_path(out: str | Path) -> Path:
    out = Path(out)
    return out.with_name(out.stem + ".summary.json")


def write_sidecar(sidecar: Sidecar, out: str | Path) -> Path:
    """Write FILE.parquet (summary also in its metadata) and FILE.summary.json, each atomically."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(sidecar.summary, indent=2, default=_json_default) + "\n"
    meta = dict(sidecar.table.schema.metadata or {})
    meta[METADATA_KEY] = text.encode()
    table = sidecar.table.replace_schema_metadata(meta)
    tmp = out.with_name(out.name + ".tmp")
    pq.write_table(table, tmp)
    os.replace(tmp, out)
    js = summary_path(out)
    tmp = js.with_name(js.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, js)
    return js


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON: {type(x).__name__}")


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
        ("awr", awr(flag, vm, p), "tab:blue"),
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
    ax.axhline(1 - p.threshold, color="tab:orange", ls=":", lw=0.8)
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
    fig.savefig(out, dpi=110)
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
