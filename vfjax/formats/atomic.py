"""Atomic file writes: a reader sees the old file or the whole new one, never part of either.

Every writer in vfjax goes through here. The data is written to a temporary file beside the
target, flushed and fsynced, renamed over the target, and the directory is fsynced so that the
rename itself survives a crash (on filesystems where a rename is not durable before that, a
crash after the rename could otherwise leave an empty file).
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

TMP_SUFFIX = ".tmp"


def tmp_path(path: str | Path) -> Path:
    """Where `path` is written before its rename (what a resumed step may clean up)."""
    path = Path(path)
    return path.with_name(path.name + TMP_SUFFIX)


def fsync_dir(directory: str | Path) -> None:
    """Make renames inside `directory` durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_open(path: str | Path, mode: str = "w", **kwargs: Any) -> Iterator[IO]:
    """`open(path, mode)` whose file appears at `path` only once the block ends without error.

    `mode` is "w" (text; `newline`, `encoding` pass through) or "wb".
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open writes only ('w' or 'wb'), not {mode!r}")
    path = Path(path)
    tmp = tmp_path(path)
    if mode == "w":
        kwargs.setdefault("encoding", "utf-8")
    try:
        with open(tmp, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    fsync_dir(path.parent)


def write_bytes(path: str | Path, data: bytes) -> Path:
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    with atomic_open(path, "w") as f:
        f.write(text)
    return Path(path)


def write_json(path: str | Path, obj: Any, **kwargs: Any) -> Path:
    """`obj` as JSON (indent 2 unless told otherwise) with a trailing newline."""
    kwargs.setdefault("indent", 2)
    return write_text(path, json.dumps(obj, **kwargs) + "\n")


def write_parquet(path: str | Path, table: Any, **kwargs: Any) -> Path:
    """A pyarrow table as a parquet file, atomically (`kwargs` go to `pq.write_table`)."""
    import pyarrow.parquet as pq

    with atomic_open(path, "wb") as f:
        pq.write_table(table, f, **kwargs)
    return Path(path)


def replace_files(pairs: list[tuple[Path, Path]]) -> None:
    """Rename each written temporary (src) over its target (dst), in order, then sync the
    directories. Several renames are not atomic as a set: callers that need a set to appear
    whole write a marker last (the export writes config.json, which readers require, last)."""
    for src, _ in pairs:
        with open(src, "rb+") as f:
            os.fsync(f.fileno())
    for src, dst in pairs:
        os.replace(src, dst)
    for d in {dst.parent for _, dst in pairs}:
        fsync_dir(d)
