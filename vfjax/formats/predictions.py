"""The per-sample predictions file (`vf eval`) and the policy-training weights sidecar
(`vf weights`): their columns, tags and readers, defined once (docs/evaluation.md,
docs/weights.md).

Both are parquet files keyed like LeRobot's frame tables (`vfjax.formats.lerobot.FRAME_KEYS`),
so a LeRobot training loop can join them on `index`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from vfjax.formats import atomic
from vfjax.formats.errors import VfError

# ------------------------------------------------------------------------- predictions

PREDICTIONS_FILE = "predictions.parquet"
# One row per store sample; an ensemble adds `v_mc_m{i}` and `p_fail_m{i}` per member.
PREDICTION_COLUMNS = (
    "episode", "dataset", "episode_index", "index", "frame_index", "timestamp", "source", "split",
    "takeover", "v_mc", "p_fail", "v_bin", "label_mc", "label_bin", "weight_mc", "mask_bin",
)  # fmt: skip
# What `vf weights` reads of it.
WEIGHTS_INPUT_COLUMNS = (
    "episode", "dataset", "episode_index", "index", "frame_index", "takeover", "v_mc", "v_bin",
)  # fmt: skip


class PredictionsError(VfError):
    """A predictions file that cannot be read or lacks what is needed of it."""


def write_predictions(columns: dict[str, np.ndarray], path: str | Path) -> Path:
    """Write the columns (PREDICTION_COLUMNS first, member columns after) atomically."""
    missing = [c for c in PREDICTION_COLUMNS if c not in columns]
    if missing:
        raise PredictionsError(f"{path}: predictions lack column(s) {', '.join(missing)}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic.write_parquet(path, pa.table(columns))


def read_predictions(
    path: str | Path, columns: tuple[str, ...] = WEIGHTS_INPUT_COLUMNS
) -> dict[str, np.ndarray]:
    """`columns` of a predictions parquet as numpy arrays (bool takeover, float64 values,
    int64 keys)."""
    path = Path(path)
    if not path.is_file():
        raise PredictionsError(f"{path}: no predictions file (run `vf eval` first)")
    try:
        names = pq.read_schema(path).names
        missing = [c for c in columns if c not in names]
        if missing:
            raise PredictionsError(f"{path}: lacks column(s) {', '.join(missing)}")
        table = pq.read_table(path, columns=list(columns))
    except (pa.ArrowException, OSError) as e:
        raise PredictionsError(f"{path}: cannot read ({e})") from e
    out = {}
    for c in columns:
        col = table[c]
        if c == "takeover":
            out[c] = np.asarray(col.to_numpy(zero_copy_only=False)).astype(bool)
        elif c in ("source", "split"):
            out[c] = np.asarray(col.to_numpy(zero_copy_only=False))
        elif c in ("episode", "dataset", "episode_index", "index", "frame_index"):
            out[c] = col.to_numpy().astype(np.int64)
        else:
            out[c] = col.to_numpy(zero_copy_only=False).astype(np.float64)
    return out


# ----------------------------------------------------------------------------- sidecar

SIDECAR_FORMAT = "vfjax-weights"
SIDECAR_VERSION = 1
METADATA_KEY = b"vfjax.weights"  # the summary, as JSON, in the sidecar's parquet metadata
# One row per dataset frame, these columns in this order.
SIDECAR_SCHEMA = pa.schema(
    [
        ("index", pa.int64()),
        ("episode_index", pa.int64()),
        ("frame_index", pa.int64()),
        ("timestamp", pa.float32()),
        ("takeover", pa.bool_()),
        ("v_mc", pa.float32()),
        ("p_fail", pa.float32()),
        ("advantage", pa.float32()),
        ("weight", pa.float32()),
    ]
)


# ------------------------------------------------------- the RA-BC progress file (LeRobot)

# lerobot-train weights samples by a progress file (`--use_rabc=true --rabc_progress_path=F`,
# read by lerobot.utils.rabc.RABCWeights, the shape of SARM's sarm_progress.parquet); the
# critic's V_mc at every frame, with the model's provenance in the parquet metadata.
PROGRESS_FILE = "valueformer_progress.parquet"
PROGRESS_METADATA_KEY = b"vfjax.progress"
PROGRESS_SCHEMA = pa.schema(
    [
        ("index", pa.int64()),
        ("episode_index", pa.int64()),
        ("frame_index", pa.int64()),
        ("progress_sparse", pa.float32()),
        ("progress_dense", pa.float32()),
    ]
)


PROGRESS_FORMAT = "vfjax-progress"
PROGRESS_VERSION = 1
# The metadata key LeRobot's own scoring scripts read for the model that made the progress
# (lerobot 0.4.4, policies/sarm/compute_rabc_weights.py), written beside vfjax.progress.
REWARD_MODEL_KEY = b"reward_model_path"


def write_progress(columns: dict[str, Any], provenance: dict[str, Any], out: str | Path) -> Path:
    """Write the progress file atomically, `provenance` as JSON in its parquet metadata (and its
    `reward_model_path`, when it has one, also under LeRobot's own key)."""
    text = json.dumps(provenance, indent=2, default=_json_default)
    extra = {}
    if provenance.get("reward_model_path"):
        extra[REWARD_MODEL_KEY] = str(provenance["reward_model_path"]).encode()
    return _write_table(PROGRESS_SCHEMA, columns, PROGRESS_METADATA_KEY, text, out, extra)


def _table(schema: pa.Schema, columns, key: bytes, text: str, extra=None) -> pa.Table:
    """`columns` as a table of `schema`, `text` in its metadata under `key` (and `extra`)."""
    return pa.table(
        {f.name: pa.array(columns[f.name], f.type) for f in schema},
        schema=schema.with_metadata({key: text.encode(), **(extra or {})}),
    )


def _write_table(
    schema: pa.Schema, columns, key: bytes, text: str, out: str | Path, extra=None
) -> Path:
    """`columns` as `schema`'s parquet file, `text` in its metadata under `key`, atomically."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    return atomic.write_parquet(out, _table(schema, columns, key, text, extra))


def read_progress_provenance(path: str | Path) -> dict[str, Any]:
    """The provenance a progress file carries in its parquet metadata."""
    return _read_metadata(path, PROGRESS_METADATA_KEY, "progress file")


def _read_metadata(path: str | Path, key: bytes, what: str) -> dict[str, Any]:
    meta = pq.read_schema(path).metadata or {}
    if key not in meta:
        raise PredictionsError(f"{path}: not a vfjax {what} (no {key!r})")
    return json.loads(meta[key])


def summary_path(out: str | Path) -> Path:
    """Where a sidecar's summary JSON lies beside it: FILE.summary.json for FILE.parquet."""
    out = Path(out)
    return out.with_name(out.stem + ".summary.json")


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON: {type(x).__name__}")


def write_sidecar(columns: dict[str, Any], summary: dict[str, Any], out: str | Path) -> Path:
    """Write FILE.parquet (the summary also in its metadata) and FILE.summary.json; returns the
    summary's path.

    Both are written whole as temporaries first, then renamed into place, the parquet last
    (`atomic.replace_files`): the parquet is the sidecar (what readers join on, and what says the
    output is there), so a kill never leaves one without its summary beside it. (Written one
    after the other, each atomically, a kill between the two left the parquet alone: found by
    a kill trial of `vf weights`, docs/reliability.md.) A kill between the two renames, an
    instant with no write or sync in it, leaves the summary alone, which the rerun's `--force`
    replaces; over an old sidecar, the new summary beside the old parquet (whose metadata still
    holds its own)."""
    text = json.dumps(summary, indent=2, default=_json_default) + "\n"
    out, js = Path(out), summary_path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    pending = [(atomic.tmp_path(js), js), (atomic.tmp_path(out), out)]
    try:
        pending[0][0].write_text(text, encoding="utf-8")
        pq.write_table(_table(SIDECAR_SCHEMA, columns, METADATA_KEY, text), pending[1][0])
        atomic.replace_files(pending)  # fsyncs both, renames in order, syncs the directory
    except BaseException:
        for tmp, _ in pending:
            tmp.unlink(missing_ok=True)
        raise
    return js


def read_sidecar_summary(path: str | Path) -> dict[str, Any]:
    """The summary a sidecar carries in its parquet metadata."""
    return _read_metadata(path, METADATA_KEY, "weights sidecar")
