"""A LeRobot dataset without some of its episodes, written by lerobot's own dataset tools: the
writer of `vf filter` (docs/weights.md).

`lerobot.datasets.dataset_tools.delete_episodes` writes the kept episodes (re-indexed 0..n-1,
frame tables, videos, episode table and stats), so the result is exactly what lerobot itself
makes of a deletion; with nothing to drop, `split_dataset` with every episode in one split
writes the same copy. Whole episodes only: lerobot 0.4.4's tools cut datasets along episode
boundaries and none trims frames inside an episode (the reasons `vf filter` stops there are in
docs/weights.md).

The new dataset is written into a temporary directory beside `out` and renamed into place once
lerobot has loaded it back, so `out` is never half-written, and the source is only read. Only
the standard library and the formats layer at the top: lerobot (torch) is imported by the
writer itself, so `vf filter`'s argument checks answer without it.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from features.scheduling import normal_scheduling
from vfjax.formats import atomic
from vfjax.formats.errors import VfError
from vfjax.formats.lerobot import CODEBASE_VERSION, INFO_PATH, open_dataset


class FilterError(VfError):
    """An output that `vf filter` may not write, or a dataset lerobot's tools cannot filter."""


def check_out(src: Path, out: Path, force: bool) -> None:
    """Refuse an output that would touch the source or replace what it should not: `out` equal
    to, inside or around the source; an existing `out` without `force`; with `force`, an
    existing `out` that is not a LeRobot dataset (it is deleted and rewritten)."""
    src, target = Path(src).resolve(), Path(out).expanduser().resolve()
    if target == src or src in target.parents or target in src.parents:
        raise FilterError(
            f"--out {out}: the source dataset {src} is never modified; name a directory outside it"
        )
    if not target.exists():
        return
    if not force:
        raise FilterError(f"{out} exists; pass --force to replace it")
    if not (target / INFO_PATH).is_file():
        raise FilterError(
            f"{out} exists and is not a LeRobot dataset (no {INFO_PATH}); --force replaces "
            "only a dataset, so remove it yourself or name another --out"
        )


def check_source(src: Path) -> None:
    """The source must be a complete dataset in the one layout lerobot 0.4.4 loads and writes
    (v3.0): lerobot's loader, given a dataset with metadata missing, would fetch it from the
    Hub into the source directory."""
    dataset = open_dataset(src)  # info, tasks and the episode table, or a DatasetError
    if dataset.version != CODEBASE_VERSION:
        raise FilterError(
            f"dataset {src}: a LeRobot {dataset.version} dataset; lerobot's dataset tools "
            f"filter {CODEBASE_VERSION} only: convert it first (python -m "
            f"lerobot.datasets.v30.convert_dataset_v21_to_v30 --repo-id=REPO --root={src} "
            "--push-to-hub=false)"
        )


def write_without_episodes(
    src: Path,
    drop: Sequence[int],
    out: Path,
    *,
    files: Mapping[str, Any] | None = None,
    force: bool = False,
) -> tuple[int, int]:
    """Write the LeRobot dataset at `src` less the episodes `drop` (episode_index values) to
    `out`, with `files` (a path inside the dataset -> a JSON-able object) added; returns the
    new dataset's (episodes, frames), as lerobot loads it back."""
    from lerobot.datasets.dataset_tools import delete_episodes, split_dataset
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    src, out = Path(src).resolve(), Path(out).expanduser().resolve()
    check_out(src, out, force)
    check_source(src)
    source = LeRobotDataset(f"local/{src.name}", root=src)
    n_src = source.meta.total_episodes
    drop = sorted(set(int(e) for e in drop))
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    try:
        # lerobot re-encodes videos here: its SVT-AV1 encoder, as root, would leave the
        # process's threads real-time
        with normal_scheduling():
            if drop:
                written = work / "dataset"
                new = delete_episodes(source, drop, output_dir=written, repo_id=f"local/{out.name}")
            else:  # lerobot's delete_episodes refuses an empty list; a one-split split copies
                split = split_dataset(source, {"kept": list(range(n_src))}, output_dir=work)
                written, new = work / "kept", split["kept"]
        n_episodes, n_frames = new.meta.total_episodes, new.meta.total_frames
        if n_episodes != n_src - len(drop):
            raise RuntimeError(f"lerobot wrote {n_episodes} episodes, not {n_src - len(drop)}")
        for name, obj in (files or {}).items():
            atomic.write_json(written / name, obj)
        if out.exists():  # --force, checked above to be a dataset: kept until the new is in
            out.rename(work / "replaced")
            try:
                written.rename(out)
            except OSError:
                (work / "replaced").rename(out)
                raise
        else:
            written.rename(out)
        atomic.fsync_dir(out.parent)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return n_episodes, n_frames
