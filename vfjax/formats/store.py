"""The feature store: its format constants and the reader (docs/feature_store.md).

This module is the one definition of the format, shared by both sides: `features/` (the writer)
imports the names and layout from here, and `vfjax/` reads through `open_store`. It imports only
the standard library, numpy, tensorstore and the formats layer (never jax or torch), so the
PyTorch side can use it.

A store is a tensorstore key-value prefix (a local directory or a cloud URL such as
`gs://bucket/path`) holding one zarr3 array per per-row quantity and a JSON header, `meta.json`,
that is written last: a prefix without it is an unfinished extraction, never a store.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tensorstore as ts

from vfjax.formats.annotations import SOURCES
from vfjax.formats.errors import VfError, reason

FORMAT = "vfjax-feature-store"
FORMAT_VERSION = 1
META_KEY = "meta.json"
# An unfinished extraction keeps its settings and one marker per finished episode here; the
# writer deletes the whole prefix once meta.json is written.
JOURNAL_PREFIX = "journal/"
PLAN_KEY = JOURNAL_PREFIX + "plan.json"
EPISODE_MARKERS = JOURNAL_PREFIX + "episodes/"

SOURCE_TAGS = SOURCES  # an episode's source: one definition, vfjax.formats.annotations
FEATURE_DTYPES = ("float16", "float32")

# Per-row arrays besides `features`, with their dtypes. `intervention` exists only in stores
# where at least one source dataset has a takeover flag.
ROW_ARRAYS: dict[str, str] = {
    "state": "float32",  # [n, state_dim] observation.state at the sampled frame
    "episode": "int32",  # [n] row of the episode table
    "index": "int64",  # [n] LeRobot's global frame index in its dataset
    "frame_index": "int32",  # [n] frame within the episode
    "timestamp": "float32",  # [n] seconds, LeRobot's timestamp of the frame
    "time_frac": "float32",  # [n] (timestamp - first) / (last - first) of the episode
    "intervention": "uint8",  # [n] 1 where the operator had taken over
}
ARRAY_NAMES = ("features", *ROW_ARRAYS)
# 256 rows of 6 x 1024 float16 make 3 MiB chunks: big enough for fast sequential reads, small
# enough that a fancy-index read of a training batch touches little extra data.
FEATURES_CHUNK_ROWS = 256
ROW_CHUNK_ROWS = 4096

EPISODE_COLUMNS = (
    "episode",  # row of this table, the value of the `episode` array
    "dataset",  # index into meta["sources"]
    "episode_index",  # LeRobot's episode index in that dataset
    "source",  # the dataset's source tag: expert, rollout or hil
    "first_row",
    "n_rows",
    "n_frames",  # the episode's full frame count in the dataset
    "fps",
    "duration_s",  # n_frames / fps
    "task",
    "outcome",  # "success", "failure" or None where the dataset records none
    "has_intervention",  # the dataset has a takeover flag (the intervention rows are real)
)


class StoreError(VfError):
    """A path or URL that does not hold a readable feature store."""


class IncompleteStoreError(StoreError):
    """An extraction that has not finished: no meta.json yet."""


def kvstore_spec(url: str | Path) -> ts.KvStore.Spec:
    """The tensorstore key-value store of a store: a local path, or any URL tensorstore reads."""
    text = str(url)
    if "://" in text:
        return ts.KvStore.Spec(text if text.endswith("/") else text + "/")
    return ts.KvStore.Spec({"driver": "file", "path": str(Path(text).expanduser().resolve()) + "/"})


def array_spec(url: str | Path, name: str, every_chunk: bool = False) -> dict[str, Any]:
    """The zarr3 TensorStore spec of one array of a store.

    `every_chunk`: the array's every chunk is on disk (EVERY_CHUNK in its header), so a missing
    one is an error, not zeros. TensorStore by default stores no chunk equal to the fill value
    (zeros) and reads an absent chunk as zeros: a chunk deleted from outside (a copy cut off, a
    file lost) would read as zero features without a word. The writer stores every chunk."""
    spec = {"driver": "zarr3", "kvstore": (kvstore_spec(url) / f"{name}/").to_json()}
    if every_chunk:
        spec["fill_missing_data_reads"] = False
    return spec


# In meta.json: the writer stored every chunk of every array (zeros included), so a reader can
# refuse a missing one. Stores written before it lack the key and are read as before.
EVERY_CHUNK = "every_chunk_stored"


def read_json(kv: ts.KvStore, key: str) -> dict[str, Any] | None:
    """A JSON object stored under `key`, or None if the key is absent."""
    result = kv.read(key).result()
    if result.state == "missing":
        return None
    return json.loads(result.value.decode("utf-8"))


def encoder_provenance(encoder: dict[str, Any]) -> str:
    """One line that names the encoder and whether it had real weights; every report repeats it."""
    where = f"{encoder['resolution']} px, {encoder['compute_dtype']}"
    if encoder.get("random_init"):
        return (
            f"{encoder['name']} RANDOM-INITIALISED (seed {encoder.get('seed')}, no pretrained "
            f"weights: features carry no visual meaning), {where}"
        )
    digest = (encoder.get("weights_sha256") or "")[:12]
    trained = f", {encoder['pretraining']}" if encoder.get("pretraining") else ""
    return (
        f"{encoder['name']} weights {encoder.get('weights')} (sha256 {digest}...){trained}, {where}"
    )


@dataclass(frozen=True)
class FeatureStore:
    """A complete feature store, opened: its header, its episode table, lazy access to arrays."""

    url: str
    meta: dict[str, Any]
    episodes: dict[str, np.ndarray] = field(repr=False)

    @property
    def n_rows(self) -> int:
        return int(self.meta["n_rows"])

    @property
    def n_episodes(self) -> int:
        return len(self.episodes["episode"])

    @property
    def n_views(self) -> int:
        return len(self.meta["views"])

    @property
    def view_dim(self) -> int:
        return int(self.meta["view_dim"])

    @property
    def stride_s(self) -> float:
        return float(self.meta["stride_s"])

    @property
    def arrays(self) -> tuple[str, ...]:
        return tuple(self.meta["arrays"])

    def provenance(self) -> str:
        return encoder_provenance(self.meta["encoder"])

    def _open(self, name: str) -> ts.TensorStore:
        if name not in self.meta["arrays"]:
            raise KeyError(f"{self.url} has no array {name!r} (it has {', '.join(self.arrays)})")
        spec = array_spec(self.url, name, every_chunk=bool(self.meta.get(EVERY_CHUNK)))
        return ts.open(spec, open=True, read=True).result()

    def _damaged(self, name: str, e: Exception) -> StoreError:
        return StoreError(
            f"{self.url}: array {name!r} cannot be read whole ({reason(e)}); the store was "
            "damaged after it was written (a file cut off or missing): extract it again with "
            "`vf extract ... --force`"
        )

    def read(self, name: str, rows: slice | np.ndarray | None = None) -> np.ndarray:
        """One array, whole or the given rows (a slice or an integer index array)."""
        array = self._open(name)
        if rows is not None:
            array = array[rows]
        try:
            return array.read().result()
        except ValueError as e:  # TensorStore's: a chunk cut off, or missing where none may be
            raise self._damaged(name, e) from None

    def load(self) -> dict[str, np.ndarray]:
        """Every array of the store, in host memory."""
        futures = {name: self._open(name).read() for name in self.arrays}
        out = {}
        for name, f in futures.items():
            try:
                out[name] = f.result()
            except ValueError as e:
                raise self._damaged(name, e) from None
        return out


def open_store(url: str | Path) -> FeatureStore:
    """Open a complete store, checking its format tag and version and its arrays' shapes."""
    url = str(url)
    kv = ts.KvStore.open(kvstore_spec(url)).result()
    meta = read_json(kv, META_KEY)
    if meta is None:
        if read_json(kv, PLAN_KEY) is not None:
            raise IncompleteStoreError(
                f"{url} is an unfinished extraction (no {META_KEY} yet); run `vf extract` with "
                "the same arguments again to finish it"
            )
        raise StoreError(f"{url} is not a feature store (no {META_KEY})")
    if meta.get("format") != FORMAT:
        raise StoreError(f"{url}/{META_KEY}: format is {meta.get('format')!r}, not {FORMAT!r}")
    if meta.get("format_version") != FORMAT_VERSION:
        raise StoreError(
            f"{url}/{META_KEY}: format version {meta.get('format_version')!r}; this vfjax reads "
            f"version {FORMAT_VERSION} (re-extract the store, or use the vfjax that wrote it)"
        )
    episodes = _episode_table(url, meta)
    _check_arrays(url, meta)
    return FeatureStore(url=url, meta=meta, episodes=episodes)


def _episode_table(url: str, meta: dict[str, Any]) -> dict[str, np.ndarray]:
    table = meta["episodes"]
    missing = [c for c in EPISODE_COLUMNS if c not in table]
    if missing:
        raise StoreError(f"{url}/{META_KEY}: episode table lacks {', '.join(missing)}")
    out = {
        c: np.asarray(table[c], dtype=object if c in ("task", "outcome") else None) for c in table
    }
    n = len(out["episode"])
    if any(len(v) != n for v in out.values()):
        raise StoreError(f"{url}/{META_KEY}: episode table columns differ in length")
    ends = out["first_row"] + out["n_rows"]
    if n and (out["first_row"][0] != 0 or np.any(out["first_row"][1:] != ends[:-1])):
        raise StoreError(f"{url}/{META_KEY}: episodes are not contiguous from row 0")
    if (ends[-1] if n else 0) != meta["n_rows"]:
        raise StoreError(
            f"{url}/{META_KEY}: episodes cover {ends[-1]} rows, n_rows is {meta['n_rows']}"
        )
    return out


def _check_arrays(url: str, meta: dict[str, Any]) -> None:
    for name, expected in meta["arrays"].items():
        try:
            array = ts.open(array_spec(url, name), open=True).result()
        except ValueError as e:
            raise StoreError(f"{url}: array {name!r} cannot be opened ({e})") from e
        if list(array.shape) != expected["shape"] or str(array.dtype.name) != expected["dtype"]:
            raise StoreError(
                f"{url}: array {name!r} is {array.dtype.name} {list(array.shape)}, the header "
                f"says {expected['dtype']} {expected['shape']}"
            )
