"""The resumable writer of the feature store (format: vfjax/formats/store.py, docs/feature_store.md).

Protocol. A fresh store gets `journal/plan.json` (the run's settings) first, then its arrays at
the planned size. Episodes are written in plan order, each to the rows after the previous one;
once its rows are durably written, a marker `journal/episodes/<ordinal>.json` records it (or
records why it was skipped). A killed run leaves rows past the last marker that the next run
overwrites. When every episode has a marker, the arrays are shrunk to the rows used, `meta.json`
is written (one atomic key write: the store is complete from that moment), and the journal is
deleted. A reader only ever trusts meta.json, so a store is never taken as whole before it is.

Replacing a complete store (`force`) never loses it to a run that does not finish. In a local
directory the new store is written beside the old one, in `<out>.vf-replacing/`, and the two
change places only once the new one is complete (the old one is renamed to `<out>.vf-replaced/`,
the new one into its place, and the old one deleted); a run stopped before that leaves the old
store as it was, and the next forced run with the same settings resumes the replacement (or,
if the replacement was complete, swaps it in; one stopped between the two renames is finished
by the next run of any kind). A
store at a URL (gs://, s3://) has no rename: there `force` deletes the old store (its meta.json
first) when the new run starts writing, which is after the whole plan has been checked.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import tensorstore as ts

from vfjax.formats.atomic import fsync_dir
from vfjax.formats.store import (
    EPISODE_COLUMNS,
    EPISODE_MARKERS,
    EVERY_CHUNK,
    JOURNAL_PREFIX,
    META_KEY,
    PLAN_KEY,
    StoreError,
    array_spec,
    kvstore_spec,
    read_json,
)


@dataclass(frozen=True)
class ArrayDef:
    dtype: str
    width: int | None  # None: one value per row
    chunk_rows: int

    def shape(self, rows: int) -> list[int]:
        return [rows] if self.width is None else [rows, self.width]

    def spec(self, url: str, name: str, rows: int) -> dict[str, Any]:
        chunk = self.shape(self.chunk_rows)
        return {
            **array_spec(url, name),
            # every chunk on disk, zeros included, so that a reader can refuse a missing one
            "store_data_equal_to_fill_value": True,
            "metadata": {
                "shape": self.shape(rows),
                "data_type": self.dtype,
                "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": chunk}},
            },
        }


class AlreadyComplete(Exception):
    """The store is complete and was made with the same settings: nothing to do."""


def _diff(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two JSON objects."""
    out = []
    for key in sorted(set(a) | set(b)):
        x, y = a.get(key), b.get(key)
        if isinstance(x, dict) and isinstance(y, dict):
            out += _diff(x, y, f"{prefix}{key}.")
        elif x != y:
            out.append(prefix + key)
    return out


def _dumps(meta: dict) -> str:
    """meta.json as indented JSON, with each episode-table column on one line."""
    body = json.dumps({k: v for k, v in meta.items() if k != "episodes"}, indent=1)
    columns = ",\n".join(f"  {json.dumps(c)}: {json.dumps(v)}" for c, v in meta["episodes"].items())
    return body[:-2] + ',\n "episodes": {\n' + columns + "\n }\n}\n"


def _marker_key(ordinal: int) -> str:
    return f"{EPISODE_MARKERS}{ordinal:08d}.json"


# Beside a local store that a forced run replaces: the new store while it is written, and the
# old one for the moment between the two renames.
REPLACING, REPLACED = ".vf-replacing", ".vf-replaced"


def _local_dir(url: str) -> Path | None:
    """The directory of a store on the local file system, or None for a URL."""
    spec = kvstore_spec(url).to_json()
    return Path(spec["path"]) if spec["driver"] == "file" else None


def _finish_swap(out: Path) -> None:
    """A forced run killed between the two renames of its swap left no store at `out`, the old
    one in `<out>.vf-replaced/` and the complete new one in `<out>.vf-replacing/`: finish it."""
    new, aside = Path(str(out) + REPLACING), Path(str(out) + REPLACED)
    if out.exists() or not aside.exists() or not (new / META_KEY).is_file():
        return
    os.rename(new, out)
    fsync_dir(out.parent)
    shutil.rmtree(aside)


class StoreWriter:
    """Open (or resume) a store at `url` for a plan; see the module docstring for the protocol."""

    def __init__(
        self, url: str, plan: dict, arrays: dict[str, ArrayDef], capacity: int, force: bool
    ):
        # A round trip through JSON makes the plan compare equal to what a later run reads back.
        plan = json.loads(json.dumps(plan))
        self.url, self.plan, self.arrays = url, plan, arrays
        self._replaces: Path | None = None  # the complete local store this run replaces
        if _local_dir(url) is not None:
            _finish_swap(_local_dir(url))
        self.kv = ts.KvStore.open(kvstore_spec(url)).result()
        meta, old_plan = read_json(self.kv, META_KEY), read_json(self.kv, PLAN_KEY)
        if meta is not None and not force:
            if {k: meta.get(k) for k in plan} == plan:
                raise AlreadyComplete(url)
            changed = _diff({k: meta.get(k) for k in plan}, plan)
            raise StoreError(
                f"{url} holds a complete feature store made with other settings "
                f"({', '.join(changed[:5])}); pass --force to overwrite it"
            )
        if meta is None and old_plan is not None and not force and old_plan != plan:
            raise StoreError(
                f"{url} holds an unfinished extraction with other settings "
                f"({', '.join(_diff(old_plan, plan)[:5])}); run it with those settings to finish "
                "it, or pass --force to start over"
            )
        if meta is None and old_plan is None and self.kv.list().result():
            raise StoreError(f"{url} is not empty and is not a feature store; choose another --out")
        where = url
        if force and meta is not None and _local_dir(url) is not None:
            # Write beside the old store; finalize() puts the new one in its place.
            self._replaces = _local_dir(url)
            where = str(self._replaces) + REPLACING
            self.kv = ts.KvStore.open(kvstore_spec(where)).result()
            meta, old_plan = read_json(self.kv, META_KEY), read_json(self.kv, PLAN_KEY)
            if meta is not None and {k: meta.get(k) for k in plan} == plan:
                # a replacement a killed run finished but did not swap in: swap it in now
                self._drop_journal()
                self._swap(Path(where), self._replaces)
                raise AlreadyComplete(url)
            if meta is None and old_plan is None and self.kv.list().result():
                raise StoreError(f"{where} is in the way of replacing {url}; remove it")
            # an unfinished replacement with these settings is resumed, any other restarted
            force = meta is not None or old_plan != plan
        if force and (meta is not None or old_plan is not None):
            self._wipe()
            old_plan = None
        if old_plan is None:
            self.kv.write(PLAN_KEY, json.dumps(plan, indent=1)).result()
            self._stores = {
                name: ts.open(
                    d.spec(where, name, capacity), create=True, delete_existing=True
                ).result()
                for name, d in arrays.items()
            }
            self.markers: dict[int, dict] = {}
        else:
            self._stores = {
                name: ts.open(
                    {**array_spec(where, name), "store_data_equal_to_fill_value": True}, open=True
                ).result()
                for name in arrays
            }
            self.markers = self._read_markers()

    def _wipe(self) -> None:
        # meta.json goes first, so that a crash halfway through never leaves a complete-looking
        # store over deleted arrays.
        self.kv.write(META_KEY, None).result()
        self.kv.delete_range(ts.KvStore.KeyRange()).result()

    def _read_markers(self) -> dict[int, dict]:
        keys = self.kv.list(
            ts.KvStore.KeyRange(EPISODE_MARKERS, EPISODE_MARKERS[:-1] + "0")
        ).result()
        reads = [self.kv.read(k) for k in keys]
        markers = {}
        for f in reads:
            marker = json.loads(f.result().value.decode("utf-8"))
            markers[marker["ordinal"]] = marker
        if sorted(markers) != list(range(len(markers))):
            raise StoreError(
                f"{self.url}: the journal's episodes are not a prefix of the plan; pass --force"
            )
        return markers

    @property
    def next_row(self) -> int:
        return sum(m.get("n_rows", 0) for m in self.markers.values() if m["status"] == "done")

    @property
    def next_episode(self) -> int:
        return sum(m["status"] == "done" for m in self.markers.values())

    def write_episode(self, ordinal: int, rows: dict[str, np.ndarray], record: dict) -> None:
        """Write one episode's rows after the previous episode's, then its marker."""
        first, n = self.next_row, len(next(iter(rows.values())))
        if set(rows) != set(self.arrays):
            raise ValueError(f"rows for {sorted(rows)}, the store has {sorted(self.arrays)}")
        futures = [
            self._stores[name][first : first + n].write(value) for name, value in rows.items()
        ]
        for f in futures:
            f.result()
        self._mark(
            ordinal,
            {
                **record,
                "status": "done",
                "episode": self.next_episode,
                "first_row": first,
                "n_rows": n,
            },
        )

    def skip_episode(self, ordinal: int, record: dict) -> None:
        self._mark(ordinal, {**record, "status": "skipped"})

    def _mark(self, ordinal: int, marker: dict) -> None:
        if ordinal != len(self.markers):
            raise ValueError(
                f"episode {ordinal} written out of order (next is {len(self.markers)})"
            )
        marker = {**marker, "ordinal": ordinal}
        self.kv.write(_marker_key(ordinal), json.dumps(marker)).result()
        self.markers[ordinal] = marker

    def finalize(self) -> dict:
        """Shrink the arrays to the rows written, write meta.json, delete the journal."""
        n_rows = self.next_row
        done = [
            self.markers[k] for k in sorted(self.markers) if self.markers[k]["status"] == "done"
        ]
        for name, store in self._stores.items():
            self._stores[name] = store.resize(
                exclusive_max=self.arrays[name].shape(n_rows), shrink_only=True
            ).result()
        meta = {
            **self.plan,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "n_rows": n_rows,
            EVERY_CHUNK: True,
            "arrays": {
                name: {"dtype": d.dtype, "shape": d.shape(n_rows), "chunk_rows": d.chunk_rows}
                for name, d in self.arrays.items()
            },
            "episodes": {c: [m[c] for m in done] for c in EPISODE_COLUMNS},
            "skipped": [
                {k: v for k, v in m.items() if k not in ("status", "ordinal")}
                for m in (self.markers[k] for k in sorted(self.markers))
                if m["status"] == "skipped"
            ],
        }
        self.kv.write(META_KEY, _dumps(meta)).result()
        self._drop_journal()
        if self._replaces is not None:
            self._swap(Path(self.kv.spec().to_json()["path"]), self._replaces)
        return meta

    def _drop_journal(self) -> None:
        self.kv.delete_range(
            ts.KvStore.KeyRange(JOURNAL_PREFIX, JOURNAL_PREFIX[:-1] + "0")
        ).result()
        spec = self.kv.spec().to_json()
        if spec["driver"] == "file":  # the file driver leaves emptied folders behind
            for folder in (EPISODE_MARKERS, JOURNAL_PREFIX):
                with contextlib.suppress(OSError):
                    os.rmdir(os.path.join(spec["path"], folder))

    @staticmethod
    def _swap(new: Path, old: Path) -> None:
        """Put the complete store `new` where `old` is, then delete `old`."""
        aside = old.with_name(old.name + REPLACED)
        shutil.rmtree(aside, ignore_errors=True)
        os.rename(old, aside)
        os.rename(new, old)
        fsync_dir(old.parent)
        shutil.rmtree(aside)
