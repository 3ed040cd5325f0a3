"""The extraction driver: LeRobot episodes -> sampled frames -> views -> DINOv3 CLS -> store.

`extract` plans the whole job first (every dataset's metadata and parquet, the stride points of
every episode, the header of every camera's video file), so that bad input is reported before
anything is encoded or written; `vf extract` plans before it even loads the encoder.
Then, episode by episode in plan order, a background thread decodes the next episode's videos
while the device encodes the current one in batches, and `StoreWriter` appends its rows and
marks it done. A rerun with the same arguments resumes after the last finished episode.
"""

from __future__ import annotations

import sys
from collections import Counter, deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from features.encoders import ViewEncoder
from features.store_writer import AlreadyComplete, ArrayDef, StoreWriter
from features.video import VideoMismatch, decode_episode, video_duration
from features.views import ViewSet
from vfjax.formats.annotations import (
    ANNOTATIONS_DIR,
    EPISODE_SOURCES_CSV,
    read_episode_sources,
)
from vfjax.formats.lerobot import (
    STATE_KEY,
    TOLERANCE_S,
    DatasetError,
    EpisodeError,
    EpisodeRef,
    FrameTables,
    LocalDataset,
    VideoSegment,
    fingerprint,
    frame_outcome,
    open_dataset,
    resolve_dataset,
    sample_indices,
)
from vfjax.formats.store import (
    FEATURE_DTYPES,
    FEATURES_CHUNK_ROWS,
    FORMAT,
    FORMAT_VERSION,
    ROW_ARRAYS,
    ROW_CHUNK_ROWS,
    SOURCE_TAGS,
    encoder_provenance,
)


@dataclass(frozen=True)
class DatasetSpec:
    root: Path
    source: str = "expert"

    @classmethod
    def parse(cls, text: str) -> DatasetSpec:
        """`PATH` or `PATH=SOURCE`, SOURCE one of expert, rollout, hil (default expert); PATH
        a directory or a repo id in LeRobot's local cache (`resolve_dataset`)."""
        path, sep, tag = text.rpartition("=")
        if sep and tag in SOURCE_TAGS:
            return cls(resolve_dataset(path), tag)
        if sep and "/" not in tag:
            raise ValueError(f"{text!r}: source tag {tag!r} is not one of {', '.join(SOURCE_TAGS)}")
        return cls(resolve_dataset(text))


@dataclass(frozen=True)
class Options:
    stride_s: float = 0.5  # seconds between samples (the paper: 15 frames at 30 fps)
    batch_size: int = 16  # samples per forward pass (each contributes one image per view)
    features_dtype: str = "float16"  # storage dtype of the features array
    skip_bad_episodes: bool = False  # skip (and report) episodes with bad videos or frames
    force: bool = False  # overwrite a complete store or restart an unfinished one
    progress: bool = True  # a progress bar on stderr, when stderr is a terminal
    prefetch: int = 1  # episodes decoded ahead of the encoder in a thread; 0: in line
    tolerance_s: float = TOLERANCE_S
    # where each episode's source comes from: "dataset" (the dataset's own record,
    # annotations/episodes.csv as vf sim writes it, the PATH=SOURCE tag for episodes it does not
    # list) or "tag" (the tag for every episode)
    source_from: str = "dataset"

    def __post_init__(self):
        if self.source_from not in SOURCE_FROM:
            raise ValueError(
                f"source_from must be one of {', '.join(SOURCE_FROM)}, got {self.source_from!r}"
            )
        if not self.stride_s > 0:
            raise ValueError(f"stride_s must be > 0, got {self.stride_s}")
        if self.prefetch < 0:
            raise ValueError(f"prefetch must be >= 0, got {self.prefetch}")
        if self.batch_size < 1:
            raise ValueError(f"batch size must be >= 1, got {self.batch_size}")
        if self.features_dtype not in FEATURE_DTYPES:
            raise ValueError(
                f"features dtype must be one of {FEATURE_DTYPES}, got {self.features_dtype!r}"
            )


SOURCE_FROM = ("dataset", "tag")


@dataclass(frozen=True)
class PlannedEpisode:
    ordinal: int  # position in the plan, the journal's key
    dataset: int  # index into the plan's datasets
    ref: EpisodeRef
    samples: np.ndarray | None  # frame indices to encode; None when the plan found a problem
    problem: EpisodeError | None = None
    source: str = "expert"  # expert | rollout | hil: the dataset's record, else the tag


def episode_sources(root: Path, options: Options) -> dict[int, str]:
    """The sources a dataset records for its episodes (`annotations/episodes.csv`'s `source`
    column), or none when `options.source_from` is "tag" or the dataset records none."""
    if options.source_from == "tag":
        return {}
    return read_episode_sources(root / ANNOTATIONS_DIR) or {}


@dataclass
class Report:
    url: str
    meta: dict
    resumed: int = 0  # episodes a previous run had finished
    already_complete: bool = False
    lines: list[str] = field(default_factory=list)


def plan(
    specs: list[DatasetSpec], views: ViewSet, options: Options
) -> tuple[list[LocalDataset], list[PlannedEpisode]]:
    """Open every dataset and find every episode's stride points; raise on bad input.

    Episode-level problems are raised too, unless options.skip_bad_episodes, in which case
    they are kept on the planned episode to be reported as skipped.
    """
    roots = [s.root.expanduser().resolve() for s in specs]
    for root in roots:
        if roots.count(root) > 1:
            raise DatasetError(root, "listed twice")
    datasets = [open_dataset(root) for root in roots]
    for ds in datasets:
        ds.check_cameras(views.cameras)
        if options.stride_s < 1 / ds.fps - 1e-9:
            raise DatasetError(
                ds.root,
                f"stride {options.stride_s} s is shorter than a frame ({1 / ds.fps:.4f} s at {ds.fps:g} fps)",
            )
        if ds.state_dim != datasets[0].state_dim:
            raise DatasetError(
                ds.root,
                f"{STATE_KEY} has {ds.state_dim} dims, but {datasets[0].root} has {datasets[0].state_dim}; "
                "one store holds one robot",
            )
    planned = []
    durations: dict[Path, float] = {}  # a v3.0 video file holds many episodes: opened once
    for d, ds in enumerate(datasets):
        tables = FrameTables(ds)
        recorded = episode_sources(ds.root, options)
        for ref in ds.episodes:
            samples, problem = None, None
            try:
                samples = _stride_points(ds, tables, ref, views, options, durations)
            except EpisodeError as e:
                if not options.skip_bad_episodes:
                    raise
                problem = e
            source = recorded.get(ref.episode_index, specs[d].source)
            planned.append(PlannedEpisode(len(planned), d, ref, samples, problem, source))
    if planned and all(p.problem for p in planned):
        e = planned[0].problem
        raise DatasetError(
            e.root,
            f"{e.problem}; no episode of the run is without a problem, so nothing is extracted",
            e.episode,
            e.camera,
        )
    return datasets, planned


def _stride_points(
    ds: LocalDataset,
    tables: FrameTables,
    ref: EpisodeRef,
    views: ViewSet,
    options: Options,
    durations: dict[Path, float],
) -> np.ndarray:
    cols = tables.read(ref)
    try:
        samples = sample_indices(cols["timestamp"], options.stride_s, ds.fps)
    except ValueError as e:
        raise EpisodeError(ds.root, str(e), ref.episode_index) from None
    for camera in views.cameras:
        segment = ref.videos.get(camera)
        if segment is None:
            raise EpisodeError(
                ds.root,
                "the episode metadata has no video of this camera",
                ref.episode_index,
                camera,
            )
        if not segment.path.is_file():
            raise EpisodeError(
                ds.root,
                f"video file {segment.path.relative_to(ds.root)} is missing",
                ref.episode_index,
                camera,
            )
        if segment.path not in durations:
            try:
                durations[segment.path] = video_duration(segment.path)
            except VideoMismatch as e:
                raise EpisodeError(ds.root, str(e), ref.episode_index, camera) from None
        _check_segment(ds, ref, camera, segment, durations[segment.path])
    return samples


def _check_segment(
    ds: LocalDataset, ref: EpisodeRef, camera: str, segment: VideoSegment, duration: float
) -> None:
    """A v3.0 episode's place in its video file (from_timestamp, to_timestamp) must lie inside
    the file; lerobot seeks there, so a segment past the end reads another episode or nothing."""
    if segment.end_s is None:
        return
    frame = 1 / ds.fps
    if not 0 <= segment.start_s < segment.end_s or segment.end_s > duration + frame:
        raise EpisodeError(
            ds.root,
            f"the episode table puts this episode at {segment.start_s:.3f} s to "
            f"{segment.end_s:.3f} s (videos/{camera}/from_timestamp, to_timestamp) of "
            f"{segment.path.relative_to(ds.root)}, which is {duration:.3f} s long",
            ref.episode_index,
            camera,
        )


def _header(
    datasets: list[LocalDataset],
    specs: list[DatasetSpec],
    views: ViewSet,
    encoder: ViewEncoder,
    options: Options,
) -> dict:
    """The settings that define the store; a resumed run must match them exactly.

    --skip-bad-episodes is not among them: it changes no finished episode, so a run stopped by a
    bad episode can be resumed with it.
    """
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "stride_s": options.stride_s,
        "features_dtype": options.features_dtype,
        "encoder": encoder.info.to_json(),
        "views": views.to_json(),
        "n_views": len(views.views),
        "view_dim": encoder.view_dim,
        "state_key": STATE_KEY,
        "state_dim": datasets[0].state_dim,
        "sources": [
            {
                "root": str(ds.root),
                "codebase_version": ds.version,
                "fingerprint": fingerprint(ds.root),
                "source": spec.source,  # the tag: the source of episodes the dataset does not record
                "episode_sources": _sources_record(ds, options),
                "fps": ds.fps,
                "robot_type": ds.robot_type,
                "takeover_key": ds.takeover_key,
                "n_episodes": len(ds.episodes),
            }
            for ds, spec in zip(datasets, specs, strict=True)
        ],
    }


def _sources_record(ds: LocalDataset, options: Options) -> str | None:
    """Where the dataset's own episode sources were read, as the header records it."""
    if episode_sources(ds.root, options):
        return f"{ANNOTATIONS_DIR}/{EPISODE_SOURCES_CSV}"
    return None


def _arrays(
    datasets: list[LocalDataset], encoder: ViewEncoder, options: Options
) -> dict[str, ArrayDef]:
    arrays = {"features": ArrayDef(options.features_dtype, encoder.dim, FEATURES_CHUNK_ROWS)}
    for name, dtype in ROW_ARRAYS.items():
        if name == "intervention" and not any(ds.takeover_key for ds in datasets):
            continue
        arrays[name] = ArrayDef(
            dtype, datasets[0].state_dim if name == "state" else None, ROW_CHUNK_ROWS
        )
    return arrays


@dataclass(frozen=True)
class _Decoded:
    cols: dict[str, np.ndarray]
    frames: dict[str, np.ndarray]  # camera -> uint8 [k, H, W, 3] at the stride points


def _decode(
    ds: LocalDataset, tables: FrameTables, p: PlannedEpisode, views: ViewSet, options: Options
) -> _Decoded:
    cols = tables.read(p.ref)
    frames = {}
    for camera in views.cameras:
        try:
            frames[camera] = decode_episode(
                p.ref.videos[camera], cols["timestamp"], p.samples, ds.fps, options.tolerance_s
            )
        except VideoMismatch as e:
            raise EpisodeError(ds.root, str(e), p.ref.episode_index, camera) from None
    return _Decoded(cols, frames)


def _encode(
    encoder: ViewEncoder, frames: dict[str, np.ndarray], batch_size: int, dtype: torch.dtype
) -> torch.Tensor:
    """Every sample's features, on the device, in the storage dtype."""
    n = len(next(iter(frames.values())))
    out = []
    for b in range(0, n, batch_size):
        batch = {
            c: torch.from_numpy(f[b : b + batch_size]).to(encoder.device, non_blocking=True)
            for c, f in frames.items()
        }
        out.append(encoder.encode(batch).to(dtype))
    return torch.cat(out)


def _rows(
    p: PlannedEpisode, cols: dict[str, np.ndarray], features: np.ndarray, episode: int, arrays: dict
) -> dict[str, np.ndarray]:
    keep = p.samples
    ts = cols["timestamp"]
    span = ts[-1] - ts[0]
    rows = {
        "features": features,
        "state": cols["state"][keep],
        "episode": np.full(len(keep), episode, np.int32),
        "index": cols["index"][keep].astype(np.int64),
        "frame_index": keep.astype(np.int32),
        "timestamp": ts[keep].astype(np.float32),
        "time_frac": ((ts[keep] - ts[0]) / span if span > 0 else np.zeros(len(keep))).astype(
            np.float32
        ),
    }
    if "intervention" in arrays:
        takeover = cols.get("takeover")
        rows["intervention"] = (
            takeover[keep] if takeover is not None else np.zeros(len(keep), bool)
        ).astype(np.uint8)
    return rows


def _record(
    ds: LocalDataset, spec: DatasetSpec, p: PlannedEpisode, cols: dict[str, np.ndarray]
) -> dict:
    outcome = p.ref.outcome or frame_outcome(cols.get("success"), cols.get("reward"))
    return {
        "dataset": p.dataset,
        "episode_index": p.ref.episode_index,
        "source": p.source,
        "n_frames": p.ref.length,
        "fps": ds.fps,
        "duration_s": p.ref.length / ds.fps,
        "task": "; ".join(p.ref.tasks),
        "outcome": outcome,
        "has_intervention": ds.takeover_key is not None,
    }


def _skip_record(p: PlannedEpisode, e: EpisodeError) -> dict:
    return {
        "dataset": p.dataset,
        "root": str(e.root),
        "episode_index": p.ref.episode_index,
        "camera": e.camera,
        "reason": e.problem,
    }


def _decoded(
    todo: list[PlannedEpisode],
    datasets: list[LocalDataset],
    views: ViewSet,
    options: Options,
    prefetch: int,
) -> Iterator[tuple[PlannedEpisode, _Decoded | EpisodeError]]:
    """Each planned episode with its decoded frames (or its problem), in plan order.

    With prefetch > 0 a background thread decodes that many episodes ahead (PyAV releases the
    GIL), overlapping the decode with the device's encoding. On a CPU the two share the cores;
    with torch's threads at every core it still paid (1.15x on two cores, docs/benchmarks.md),
    and with one core left to the decoder it lost (0.68x), so the default is 1 on every device.
    """
    tables = [FrameTables(ds) for ds in datasets]

    def load(p: PlannedEpisode) -> _Decoded | EpisodeError:
        if p.problem:
            return p.problem
        try:
            return _decode(datasets[p.dataset], tables[p.dataset], p, views, options)
        except EpisodeError as e:
            return e

    if prefetch == 0:
        for p in todo:
            yield p, load(p)
        return
    pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="decode")
    try:
        pending = deque(pool.submit(load, p) for p in todo[:prefetch])
        for k, p in enumerate(todo):
            result = pending.popleft().result()
            if k + prefetch < len(todo):
                pending.append(pool.submit(load, todo[k + prefetch]))
            yield p, result
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


@dataclass(frozen=True)
class Encoded:
    """One episode, encoded: its frame table's columns and every sample's features (numpy, in
    the storage dtype)."""

    cols: dict[str, np.ndarray]
    features: np.ndarray


def encode_episode(encoder: ViewEncoder, decoded: _Decoded, options: Options) -> Encoded:
    features = _encode(
        encoder, decoded.frames, options.batch_size, getattr(torch, options.features_dtype)
    )
    return Encoded(decoded.cols, features.cpu().numpy())


def encode_here(
    encoder: ViewEncoder,
    todo: list[PlannedEpisode],
    datasets: list[LocalDataset],
    views: ViewSet,
    options: Options,
) -> Iterator[tuple[PlannedEpisode, Encoded | EpisodeError]]:
    """The episodes to do, decoded and encoded in this process, in plan order."""
    episodes = _decoded(todo, datasets, views, options, options.prefetch)
    try:
        for p, decoded in episodes:
            if isinstance(decoded, EpisodeError):
                yield p, decoded
            else:
                yield p, encode_episode(encoder, decoded, options)
    finally:
        episodes.close()


def extract(
    url: str,
    specs: list[DatasetSpec],
    views: ViewSet,
    encoder: ViewEncoder,
    options: Options,
    planned: tuple[list[LocalDataset], list[PlannedEpisode]] | None = None,
    encoded: Callable[..., Iterator[tuple[PlannedEpisode, Encoded | EpisodeError]]] | None = None,
) -> Report:
    """Write (or finish) the feature store at url; see the module docstring.

    `planned`: what `plan(specs, views, options)` returned, where the caller planned first.
    `encoded`: what decodes and encodes the episodes to do, given `(todo, datasets, views,
    options)`, yielding each in plan order (default: this process, `encode_here` with this
    `encoder`; `features.extract_ray` on a Ray cluster). This process writes every row.
    """
    datasets, planned = plan(specs, views, options) if planned is None else planned
    header = _header(datasets, specs, views, encoder, options)
    arrays = _arrays(datasets, encoder, options)
    capacity = sum(len(p.samples) for p in planned if p.samples is not None)
    try:
        writer = StoreWriter(url, header, arrays, capacity, options.force)
    except AlreadyComplete:
        from vfjax.formats.store import open_store

        report = Report(url, open_store(url).meta, already_complete=True)
        report.lines = [
            f"{url} is already complete with these settings; nothing to do",
            *_summary(report.meta),
        ]
        return report
    resumed = len(writer.markers)
    todo = planned[resumed:]
    from tqdm import tqdm

    bar = tqdm(
        total=writer.next_row + sum(len(p.samples) for p in todo if p.samples is not None),
        initial=writer.next_row,
        unit="sample",
        disable=None if options.progress else True,  # None: only on a terminal, as tqdm does
        file=sys.stderr,
        dynamic_ncols=True,
    )
    if encoded is None:
        episodes = encode_here(encoder, todo, datasets, views, options)
    else:
        episodes = encoded(todo, datasets, views, options)
    try:
        for p, done in episodes:
            ds, spec = datasets[p.dataset], specs[p.dataset]
            if isinstance(done, EpisodeError):
                if not options.skip_bad_episodes:
                    raise done
                writer.skip_episode(p.ordinal, _skip_record(p, done))
                continue
            bar.set_postfix_str(f"{ds.root.name} episode {p.ref.episode_index}", refresh=False)
            if not np.isfinite(done.features).all():
                raise DatasetError(
                    ds.root,
                    f"the encoder gave non-finite features (overflow in {options.features_dtype}?)",
                    p.ref.episode_index,
                )
            rows = _rows(p, done.cols, done.features, writer.next_episode, arrays)
            writer.write_episode(p.ordinal, rows, _record(ds, spec, p, done.cols))
            bar.update(len(p.samples))
    finally:
        episodes.close()
        bar.close()
    if writer.next_row == 0:
        first = next(m for m in writer.markers.values() if m["status"] == "skipped")
        raise DatasetError(
            Path(first["root"]),
            f"{first['reason']}; every episode of the run was skipped, so nothing is written "
            f"to {url}",
            first["episode_index"],
            first["camera"],
        )
    meta = writer.finalize()
    report = Report(url, meta, resumed=resumed)
    report.lines = [f"wrote {url}", *_summary(meta)]
    if resumed:
        report.lines.insert(1, f"  resumed: {resumed} episodes were finished by an earlier run")
    return report


def _summary(meta: dict) -> list[str]:
    """The report of a store: what it holds, the encoder that made it, what was skipped."""
    eps = meta["episodes"]
    lines = [
        f"  {meta['n_rows']} rows (one every {meta['stride_s']} s), {len(eps['episode'])} episodes; "
        f"{meta['n_views']} views x {meta['view_dim']} = {meta['n_views'] * meta['view_dim']} "
        f"features ({meta['features_dtype']})",
    ]
    for d, src in enumerate(meta["sources"]):
        n_rows = sum(n for ds, n in zip(eps["dataset"], eps["n_rows"], strict=True) if ds == d)
        n_eps = sum(ds == d for ds in eps["dataset"])
        counts = Counter(s for ds, s in zip(eps["dataset"], eps["source"], strict=True) if ds == d)
        where = src.get("episode_sources")
        by_source = ", ".join(f"{counts[s]} {s}" for s in SOURCE_TAGS if counts[s])
        lines.append(
            f"  {src['source']:8s} {src['root']} ({src['codebase_version']}): {n_eps} episodes, {n_rows} rows"
            f"; sources {by_source} ({f'from {where}, else the tag' if where else 'the tag'})"
        )
    lines.append(f"  encoder: {encoder_provenance(meta['encoder'])}")
    if meta["skipped"]:
        lines.append(f"  skipped {len(meta['skipped'])} episodes:")
        lines += [
            f"    dataset {s['root']}, episode {s['episode_index']}"
            + (f", camera {s['camera']}" if s["camera"] else "")
            + f": {s['reason']}"
            for s in meta["skipped"]
        ]
    return lines
