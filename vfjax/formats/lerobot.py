"""Local LeRobot datasets (codebase v2.0, v2.1, v3.0), read in place, and stride sampling.

v3.0 is read through lerobot's own `LeRobotDatasetMetadata` (its episode table, path templates
and per-episode video offsets). lerobot 0.4.4 refuses v2.x roots (it only converts them, in
place), so v2.x is read from its documented layout with lerobot's constants and legacy loaders:
`meta/info.json` with the `data_path` / `video_path` templates, `meta/episodes.jsonl`, and one
parquet and one mp4 per episode and camera. Nothing here writes to a dataset or asks a hub.

Problems confined to one episode raise `EpisodeError` (the extraction may skip the episode);
anything else about a dataset raises `DatasetError`. Both name the dataset, and where it applies
the episode and camera.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from vfjax.formats.errors import VfError

V2_VERSIONS = ("v2.0", "v2.1")
V3_VERSION = "v3.0"
STATE_KEY = "observation.state"
TAKEOVER_KEYS = ("intervention", "is_intervention")  # the takeover flag, where a dataset has one
SUCCESS_KEY = "next.success"  # per-frame success flag of gym-style rollouts
# How far a video frame's time may be from the parquet's timestamp: lerobot's own default
# (`LeRobotDataset(tolerance_s=1e-4)`), so what lerobot reads, this reads.
TOLERANCE_S = 1e-4


class DatasetError(VfError):
    """A dataset that cannot be read; the message names the dataset, episode and camera."""

    def __init__(
        self, root: Path, message: str, episode: int | None = None, camera: str | None = None
    ):
        self.root, self.episode, self.camera, self.problem = root, episode, camera, message
        where = [f"dataset {root}"]
        if episode is not None:
            where.append(f"episode {episode}")
        if camera is not None:
            where.append(f"camera {camera}")
        super().__init__(f"{', '.join(where)}: {message}")


class EpisodeError(DatasetError):
    """A problem confined to one episode: `--skip-bad-episodes` skips it and reports it."""


@dataclass(frozen=True)
class VideoSegment:
    """Where an episode's frames of one camera are: a file and the episode's start time in it."""

    path: Path
    start_s: float = 0.0  # v3.0 concatenates episodes in one file; v2.x starts each at 0
    end_s: float | None = None  # v3.0: where the next episode starts; v2.x: the file's end


@dataclass(frozen=True)
class EpisodeRef:
    episode_index: int
    length: int  # frame count recorded in the episode metadata
    tasks: tuple[str, ...]
    outcome: str | None  # from the episode metadata, where it records one
    data_path: Path
    videos: dict[str, VideoSegment] = field(repr=False)


@dataclass(frozen=True)
class LocalDataset:
    root: Path
    version: str
    fps: float
    robot_type: str | None
    features: dict = field(repr=False)
    episodes: tuple[EpisodeRef, ...] = field(repr=False)

    @property
    def video_keys(self) -> tuple[str, ...]:
        return tuple(k for k, f in self.features.items() if f["dtype"] == "video")

    @property
    def takeover_key(self) -> str | None:
        return next((k for k in TAKEOVER_KEYS if k in self.features), None)

    @property
    def state_dim(self) -> int:
        return int(np.prod(self.features[STATE_KEY]["shape"]))

    def check_cameras(self, cameras: tuple[str, ...]) -> None:
        """Every camera must be a video feature of the dataset (a dataset-wide problem)."""
        for camera in cameras:
            if camera not in self.features:
                raise DatasetError(
                    self.root,
                    f"the views use camera {camera}, which the dataset does not have "
                    f"(its cameras: {', '.join(self.video_keys) or 'none'}); pass --views",
                    camera=camera,
                )
            if self.features[camera]["dtype"] != "video":
                raise DatasetError(
                    self.root,
                    f"stored as {self.features[camera]['dtype']}, only video cameras are read",
                    camera=camera,
                )


def open_dataset(root: str | Path) -> LocalDataset:
    """Read a local dataset's metadata; a path that is not a complete dataset is a DatasetError."""
    root = Path(root).expanduser().resolve()
    info_path = root / "meta" / "info.json"
    if not root.is_dir():
        raise DatasetError(root, "no such directory")
    if not info_path.is_file():
        raise DatasetError(root, "not a LeRobot dataset: meta/info.json is missing")
    try:
        info = json.loads(info_path.read_text(encoding="utf-8"))
        version = str(info["codebase_version"])
        fps = float(info["fps"])
        features = info["features"]
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise DatasetError(
            root, f"meta/info.json lacks codebase_version, fps or features ({e!r})"
        ) from e
    if STATE_KEY not in features:
        raise DatasetError(root, f"no {STATE_KEY} feature (the value model needs the robot state)")
    if not fps > 0:
        raise DatasetError(root, f"meta/info.json fps is {fps}")
    if version in V2_VERSIONS:
        episodes = _v2_episodes(root, info)
    elif version == V3_VERSION:
        episodes = _v3_episodes(root)
    else:
        raise DatasetError(root, f"codebase_version {version!r} is not one of v2.0, v2.1, v3.0")
    if len(episodes) != info.get("total_episodes", len(episodes)):
        raise DatasetError(
            root,
            f"meta/info.json says {info['total_episodes']} episodes, the metadata lists {len(episodes)}",
        )
    return LocalDataset(root, version, fps, info.get("robot_type"), features, tuple(episodes))


def _outcome(record: dict) -> str | None:
    if isinstance(record.get("outcome"), str) and record["outcome"] in ("success", "failure"):
        return record["outcome"]
    if isinstance(record.get("success"), bool):
        return "success" if record["success"] else "failure"
    return None


def _v2_episodes(root: Path, info: dict) -> list[EpisodeRef]:
    from lerobot.datasets.utils import LEGACY_EPISODES_PATH
    from lerobot.datasets.v30.convert_dataset_v21_to_v30 import legacy_load_episodes

    if not (root / LEGACY_EPISODES_PATH).is_file():
        raise DatasetError(
            root,
            f"not a complete {info['codebase_version']} dataset: {LEGACY_EPISODES_PATH} is missing",
        )
    try:
        records = legacy_load_episodes(root)
        chunks_size = int(info["chunks_size"])
        data_path, video_path = info["data_path"], info.get("video_path")
    except (KeyError, TypeError, ValueError) as e:
        raise DatasetError(root, f"cannot read the episode metadata ({e!r})") from e
    video_keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    episodes = []
    for index, record in records.items():
        chunk = index // chunks_size
        videos = {
            key: VideoSegment(
                root / video_path.format(episode_chunk=chunk, video_key=key, episode_index=index)
            )
            for key in video_keys
        }
        episodes.append(
            EpisodeRef(
                episode_index=index,
                length=int(record["length"]),
                tasks=tuple(record.get("tasks", ())),
                outcome=_outcome(record),
                data_path=root / data_path.format(episode_chunk=chunk, episode_index=index),
                videos=videos,
            )
        )
    return episodes


def _v3_episodes(root: Path) -> list[EpisodeRef]:
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.datasets.utils import DEFAULT_TASKS_PATH, EPISODES_DIR

    # LeRobotDatasetMetadata falls back to downloading (and creates meta/) when a file is
    # missing; check completeness first so that a local path is only ever read.
    for needed, what in ((DEFAULT_TASKS_PATH, "file"), (EPISODES_DIR, "dir")):
        path = root / needed
        if not (path.is_file() if what == "file" else any(path.glob("*/*.parquet"))):
            raise DatasetError(root, f"not a complete v3.0 dataset: {needed} is missing")
    try:
        meta = LeRobotDatasetMetadata(repo_id=f"local/{root.name}", root=root)
    except Exception as e:  # lerobot raises many types here; all mean "cannot read"
        raise DatasetError(
            root, f"lerobot cannot read the metadata ({type(e).__name__}: {e})"
        ) from e
    table = meta.episodes.to_dict()
    episodes = []
    for row, index in enumerate(table["episode_index"]):
        record = {k: v[row] for k, v in table.items()}
        videos = {}
        for key in meta.video_keys:
            if record.get(f"videos/{key}/chunk_index") is None:
                continue  # no video of this camera for this episode: reported when it is read
            videos[key] = VideoSegment(
                root / meta.get_video_file_path(row, key),
                float(record[f"videos/{key}/from_timestamp"]),
                float(record[f"videos/{key}/to_timestamp"]),
            )
        episodes.append(
            EpisodeRef(
                episode_index=int(index),
                length=int(record["length"]),
                tasks=tuple(record.get("tasks") or ()),
                outcome=_outcome(record),
                data_path=root / meta.get_data_file_path(row),
                videos=videos,
            )
        )
    return episodes


def fingerprint(root: Path) -> str:
    """A digest of the dataset: every metadata file's bytes, and every other file's path and size.

    Hashing the videos themselves would cost a read of the whole dataset; their sizes catch a
    re-encoded or replaced file, which is what a resumed extraction must notice.
    """
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        rel = path.relative_to(root).as_posix()
        digest.update(rel.encode() + b"\0")
        if rel.startswith("meta/"):
            digest.update(path.read_bytes())
        else:
            digest.update(str(os.path.getsize(path)).encode())
    return "sha256:" + digest.hexdigest()


class FrameTables:
    """The per-frame parquet columns of a dataset's episodes, reading each data file once."""

    def __init__(self, dataset: LocalDataset):
        self.dataset = dataset
        self._path: Path | None = None
        self._table: pa.Table | None = None
        names = [STATE_KEY, SUCCESS_KEY, *TAKEOVER_KEYS]
        self.columns = ["timestamp", "frame_index", "index", "episode_index"] + [
            k for k in names if k in dataset.features
        ]

    def read(self, episode: EpisodeRef) -> dict[str, np.ndarray]:
        """timestamp, frame_index, index, state, and takeover / success where present."""
        root, index = self.dataset.root, episode.episode_index
        if not episode.data_path.is_file():
            raise EpisodeError(
                root, f"data file {episode.data_path.relative_to(root)} is missing", index
            )
        if self._path != episode.data_path:
            try:
                self._table = pq.read_table(episode.data_path, columns=self.columns)
            except (pa.ArrowException, OSError) as e:
                raise EpisodeError(
                    root, f"cannot read {episode.data_path.relative_to(root)} ({e})", index
                ) from e
            self._path = episode.data_path
        table = self._table
        if self.dataset.version == V3_VERSION:  # one file holds many episodes
            table = table.filter(pc.equal(table["episode_index"], index))
        cols = {
            "timestamp": table["timestamp"].to_numpy().astype(np.float64),
            "frame_index": table["frame_index"].to_numpy(),
            "index": table["index"].to_numpy(),
            "state": _matrix(table[STATE_KEY], self.dataset.state_dim),
        }
        key = self.dataset.takeover_key
        if key is not None:
            cols["takeover"] = _matrix(table[key], 1)[:, 0] > 0.5
        if SUCCESS_KEY in table.column_names:
            cols["success"] = _matrix(table[SUCCESS_KEY], 1)[:, 0] > 0.5
        _check_frames(self.dataset, episode, cols)
        return cols


def _matrix(column: pa.ChunkedArray, width: int) -> np.ndarray:
    """A fixed-size-list (or scalar) column as a float [n, width] array."""
    array = column.combine_chunks()
    if pa.types.is_fixed_size_list(array.type) or pa.types.is_list(array.type):
        array = array.flatten()
    return np.asarray(array.to_numpy(zero_copy_only=False), dtype=np.float32).reshape(
        len(column), width
    )


def _check_frames(dataset: LocalDataset, episode: EpisodeRef, cols: dict[str, np.ndarray]) -> None:
    root, index = dataset.root, episode.episode_index
    n = len(cols["timestamp"])
    if n == 0:
        raise EpisodeError(root, "the parquet has no frames for this episode", index)
    if n != episode.length:
        raise EpisodeError(
            root, f"the parquet has {n} frames, the episode metadata says {episode.length}", index
        )
    if not np.array_equal(cols["frame_index"], np.arange(n)):
        raise EpisodeError(root, "frame_index is not 0, 1, ..., n-1 in parquet order", index)
    if np.any(np.diff(cols["timestamp"]) <= 0):
        raise EpisodeError(root, "timestamps do not increase", index)


def sample_indices(timestamps: np.ndarray, stride_s: float, fps: float) -> np.ndarray:
    """Frames nearest to t0, t0 + stride_s, t0 + 2 stride_s, ... up to the last timestamp.

    Sampling by time rather than by frame count makes a 0.5 s stride mean the same at any frame
    rate (every 15th frame at 30 fps, every 25th at 50 fps). A tie goes to the earlier frame.
    Raises ValueError when a stride point has no frame within half a frame period (a gap).
    """
    ts = np.asarray(timestamps, dtype=np.float64)
    t0 = ts[0]
    # The 1e-6 absorbs float32 timestamps: 13.0 s stored as 12.9999995 still counts as a point.
    targets = t0 + stride_s * np.arange(int(np.floor((ts[-1] - t0) / stride_s + 1e-6)) + 1)
    right = np.clip(np.searchsorted(ts, targets), 0, len(ts) - 1)
    left = np.clip(right - 1, 0, len(ts) - 1)
    picks = np.where(targets - ts[left] <= ts[right] - targets + 1e-6, left, right)
    gap = np.abs(ts[picks] - targets)
    if np.any(gap > 0.5 / fps + TOLERANCE_S):
        k = int(np.argmax(gap))
        raise ValueError(f"no frame within half a frame period of t = {targets[k]:.3f} s")
    return picks
