"""A run's predictions joined onto a LeRobot dataset's frames, and the weights sidecar built
from them (docs/weights.md).

Policy training sees every frame at the dataset's rate, the critic answered every `stride_s`:
`join` holds its outputs onto every frame by a causal hold (the last answer at or before the
frame in its episode, what the critic running live at 2 Hz would have said), and
`build_sidecar` weights every frame with a scheme of `vfjax.weights`. The files are defined in
`vfjax.formats.predictions` (`read_predictions`, `SIDECAR_SCHEMA`, `write_sidecar`) and the
dataset's frame table is `vfjax.formats.lerobot.read_frame_table`'s; which of a store's datasets
the predictions' rows are comes from the run directory (`vfjax.rundir`). No jax, no torch:
numpy and pyarrow.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from vfjax import rundir
from vfjax.formats import predictions as P
from vfjax.formats.errors import VfError
from vfjax.weights import WeightParams, WeightsError, advantage, summarize, weights

# ------------------------------------------------------------------------ which dataset


def resolve_dataset(preds: dict[str, np.ndarray], dataset_root: Path, run_dir: Path | None) -> int:
    """Which of the store's datasets DATASET is: the only one in the predictions, or the one
    whose root the run's store header (RUN/assets.json, or the store's meta.json) names."""
    ids = sorted(set(preds["dataset"].tolist()))
    if len(ids) == 1:
        return ids[0]
    target = Path(dataset_root).resolve()
    for i, s in enumerate(_store_sources(run_dir)):
        root = s.get("root") if isinstance(s, dict) else None
        if root and Path(root).expanduser().resolve() == target:
            return i
    raise WeightsError(
        f"the predictions hold datasets {', '.join(map(str, ids))} and the run's store header "
        f"does not name {dataset_root}; pass --dataset-index (the store's source order)"
    )


def _store_sources(run_dir: Path | None) -> list:
    """The `sources` of the store header the run in `run_dir` records ([] where it has none)."""
    if run_dir is None:
        return []
    try:
        meta = rundir.load_run(run_dir, need_checkpoint=False).store_meta()
    except VfError:
        return []
    sources = meta.get("sources")
    return sources if isinstance(sources, list) else []


# ------------------------------------------------------------------------------ joining


@dataclass
class Joined:
    """A dataset's frames with the critic's outputs held onto them."""

    frames: dict[str, np.ndarray]  # formats.lerobot.read_frame_table's, by (episode, frame)
    v_mc: np.ndarray  # per frame, NaN on frames of episodes without predictions
    v_bin: np.ndarray
    covered: np.ndarray  # per frame: its episode has predictions
    missing: list[int]  # episode_index values without predictions
    # The answers themselves: their frame rows (sorted), V_mc and episode_index.
    samples: tuple[np.ndarray, np.ndarray, np.ndarray] | None = field(repr=False, default=None)

    def v_mc_dense(self) -> np.ndarray:
        """Offline, V_mc read between two answers: linear between the answers before and after
        the frame in its episode, held before the first and after the last (NaN uncovered)."""
        pos, v, sample_ep = self.samples
        n, m, ep = len(self.v_mc), len(pos), self.frames["episode_index"]
        k = np.searchsorted(pos, np.arange(n), side="right") - 1
        kk, nxt = np.clip(k, 0, m - 1), np.clip(k + 1, 0, m - 1)
        between = (k >= 0) & (sample_ep[kk] == ep) & (k + 1 < m) & (sample_ep[nxt] == ep)
        with np.errstate(invalid="ignore", divide="ignore"):  # u is used only where `between`
            u = (np.arange(n) - pos[kk]) / (pos[nxt] - pos[kk])
            return np.where(between, v[kk] + u * (v[nxt] - v[kk]), self.v_mc)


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
    return Joined(frames, v_mc, v_bin, covered, missing, (pos, p["v_mc"], p["episode_index"]))


def build_progress(joined: Joined) -> dict[str, np.ndarray]:
    """The critic's progress at every frame in the columns LeRobot's RA-BC reads
    (`lerobot.utils.rabc.RABCWeights`; `vfjax.formats.predictions.PROGRESS_SCHEMA`):
    `progress_sparse`, the causal hold (what the live critic said at the frame), and
    `progress_dense`, linear between its answers; NaN on frames of episodes without predictions
    (RA-BC gives those its fallback weight)."""
    f = joined.frames
    return {
        "index": f["index"],
        "episode_index": f["episode_index"],
        "frame_index": f["frame_index"],
        "progress_sparse": joined.v_mc,
        "progress_dense": joined.v_mc_dense(),
    }


@dataclass
class Sidecar:
    """One row per dataset frame (`P.SIDECAR_SCHEMA`'s columns, as numpy) and its summary."""

    columns: dict[str, np.ndarray]
    summary: dict[str, Any]

    @property
    def table(self) -> pa.Table:
        return pa.table(self.columns, schema=P.SIDECAR_SCHEMA)

    def write(self, out: str | Path) -> Path:
        """FILE.parquet (the summary also in its metadata) and FILE.summary.json, the parquet
        renamed into place last (`vfjax.formats.predictions.write_sidecar`); returns the
        summary's path."""
        return P.write_sidecar(self.columns, self.summary, out)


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
    params = params.at_fps(f.get("fps"))  # awr's look-ahead in this dataset's frames
    w = np.empty(len(ep), np.float64)
    a = np.full(len(ep), np.nan)
    w[cov] = weights(flag[cov], joined.v_mc[cov], joined.v_bin[cov], params, ep[cov])
    a[cov] = advantage(joined.v_mc[cov], params.frames(), ep[cov])
    w[~cov] = np.where(flag[~cov], params.takeover_weight, 1.0)
    summary = {
        "format": P.SIDECAR_FORMAT,
        "format_version": P.SIDECAR_VERSION,
        **summarize(w, flag, params, ep, scored=cov),
        "hold": "causal",
        "n_filled_episodes": len(joined.missing),
        "filled_episodes": joined.missing,
        "fps": f.get("fps"),
        "takeover_key": f.get("takeover_key"),
    }
    columns = {
        "index": f["index"],
        "episode_index": ep,
        "frame_index": f["frame_index"],
        "timestamp": f["timestamp"],
        "takeover": flag,
        "v_mc": joined.v_mc,
        "p_fail": 1.0 - joined.v_bin,
        "advantage": a,
        "weight": w,
    }
    return Sidecar(columns, summary)
