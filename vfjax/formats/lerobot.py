"""Local LeRobot datasets (codebase v2.0, v2.1, v3.0), read in place with pyarrow alone.

This is the one reader of LeRobot metadata and frame tables in vfjax; it imports neither lerobot
nor torch (the formats layer: stdlib, numpy, pyarrow). The layout it reads is lerobot 0.4.4's,
named by the module constants below with lerobot's own names and values (from
`lerobot.datasets.utils` unless a comment says otherwise). tests/test_lerobot_format.py pins
every constant to lerobot's value and checks, on datasets written by lerobot's own writer, that the
v3.0 episodes read here are those `LeRobotDatasetMetadata` reads.

- Every version: `meta/info.json` (`INFO_PATH`), with `codebase_version`, `fps`, `features`,
  `total_episodes` and the `data_path` / `video_path` templates.
- v3.0: the episode table `meta/episodes/chunk-*/file-*.parquet` (`EPISODES_DIR`), read as
  lerobot's `load_episodes` reads it: every `*/*.parquet` there in sorted order, the `stats/`
  columns left out, one row per episode with `episode_index`, `length`, `tasks`,
  `data/chunk_index`, `data/file_index`, `dataset_from_index`, `dataset_to_index` and per camera
  `videos/<key>/chunk_index`, `file_index`, `from_timestamp`, `to_timestamp`. A data or video
  file holds many episodes; the paths are the info.json templates filled with those indices, as
  `LeRobotDatasetMetadata.get_data_file_path` / `get_video_file_path` fill them. lerobot also
  requires `meta/tasks.parquet` (`DEFAULT_TASKS_PATH`), so `open_dataset` does.
- v2.0 / v2.1 (lerobot 0.4.4 no longer reads these; it only converts them in place):
  `meta/episodes.jsonl` (`LEGACY_EPISODES_PATH`), read as lerobot's `legacy_load_episodes` reads
  it (sorted by `episode_index`), and one parquet and one mp4 per episode and camera at the
  info.json templates, with `episode_chunk = episode_index // chunks_size`.

One metadata reading (`read_info`, `episode_records`) serves three views: `open_dataset` (the
extraction's: episodes with their data and video files), `read_lerobot_episodes` (the annotation
tables': episode durations and recorded outcomes) and `read_frame_table` (the policy weights':
every frame's keys and takeover flag). Nothing here writes to a dataset or asks a hub: a dataset
named by a repo id is read from LeRobot's local cache (`resolve_dataset`).

LeRobot's HIL conventions are read as its tools record them: the takeover flag under any of
`TAKEOVER_KEYS`, an episode's outcome from `next.success` (or a sparse `next.reward`) where the
episode metadata records none (`frame_outcome`).

Problems confined to one episode raise `EpisodeError` (the extraction may skip the episode);
anything else about a dataset raises `DatasetError`. Both name the dataset, and where it applies
the episode and camera.
"""

from __future__ import annotations

import glob
import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from vfjax.formats.annotations import EpisodeInfo
from vfjax.formats.errors import VfError, reason

# lerobot 0.4.4's layout (lerobot.datasets.utils); tests/test_lerobot_format.py pins each value.
INFO_PATH = "meta/info.json"
EPISODES_DIR = "meta/episodes"  # v3.0: chunk-*/file-*.parquet, one row per episode
DEFAULT_TASKS_PATH = "meta/tasks.parquet"  # v3.0
LEGACY_EPISODES_PATH = "meta/episodes.jsonl"  # v2.0, v2.1
DATA_DIR = "data"  # the frame tables, every version
CODEBASE_VERSION = "v3.0"  # lerobot.datasets.lerobot_dataset.CODEBASE_VERSION
V21 = "v2.1"  # lerobot.datasets.v30.convert_dataset_v21_to_v30.V21

V2_VERSIONS = ("v2.0", V21)
V3_VERSION = CODEBASE_VERSION
STATE_KEY = "observation.state"
# The takeover flag, where a dataset has one, under the names LeRobot's HIL tools record it:
# `intervention` (gym-hil's and this project's simulator), `is_intervention` (the teleoperators'
# event, `lerobot.teleoperators.utils.TeleopEvents.IS_INTERVENTION`) and
# `complementary_info.is_intervention` (that event as `ReplayBuffer.to_lerobot_dataset` writes
# a transition's complementary_info). The first one a dataset has is used.
TAKEOVER_KEYS = ("intervention", "is_intervention", "complementary_info.is_intervention")
SUCCESS_KEY = "next.success"  # per-frame success flag of gym-style rollouts (lerobot-eval's)
REWARD_KEY = "next.reward"  # lerobot.utils.constants.REWARD
FRAME_KEYS = ("index", "episode_index", "frame_index")  # how a frame table is keyed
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
    # v3.0: the episode's global frame indices [from, to) (`dataset_from_index`,
    # `dataset_to_index`), which lerobot reads its frames by; None for v2.x
    frames: tuple[int, int] | None = None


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


# A dataset named by its Hub repo id (`org/name`) is looked for where lerobot keeps it:
# `lerobot.utils.constants.HF_LEROBOT_HOME`, which is $HF_LEROBOT_HOME, else $HF_HOME/lerobot,
# else $XDG_CACHE_HOME/huggingface/lerobot, else ~/.cache/huggingface/lerobot (huggingface_hub's
# HF_HOME rule). Written out here because the formats layer imports neither lerobot nor the hub;
# tests/test_lerobot_hil.py checks it against lerobot's constant.
_REPO_ID = re.compile(r"[A-Za-z0-9][\w.-]*/[A-Za-z0-9][\w.-]*")


def lerobot_home() -> Path:
    """LeRobot's local dataset folder, as `lerobot.utils.constants.HF_LEROBOT_HOME` computes it."""
    cache = os.getenv("XDG_CACHE_HOME", os.path.join("~", ".cache"))
    hf_home = os.path.expanduser(os.getenv("HF_HOME", os.path.join(cache, "huggingface")))
    return Path(os.getenv("HF_LEROBOT_HOME", Path(hf_home) / "lerobot")).expanduser()


def resolve_dataset(root: str | Path) -> Path:
    """A dataset argument as a directory: a path that exists, else a repo id (`org/name`) found
    in LeRobot's local cache (`lerobot_home() / repo_id`, where `LeRobotDataset(repo_id)` keeps
    it). Nothing is downloaded: a repo id absent from the cache is a DatasetError saying so."""
    path = Path(root).expanduser()
    if path.exists() or not _REPO_ID.fullmatch(str(root)):
        return path.resolve()
    cached = lerobot_home() / str(root)
    if cached.is_dir():
        return cached.resolve()
    raise DatasetError(
        Path(str(root)),
        f"no such directory, and no dataset {root} in LeRobot's local cache ({cached}; "
        "HF_LEROBOT_HOME moves it); vfjax reads local datasets only and never downloads one: "
        "fetch it first where the Hub is reachable (LeRobotDataset or huggingface_hub)",
    )


_resolve = resolve_dataset


def read_info(root: Path) -> dict[str, Any]:
    """`meta/info.json` of the dataset at `root`, checked: a supported `codebase_version`, a
    positive finite `fps` (a number, not a bool), `features` (where given) a JSON object."""
    if not root.is_dir():
        raise DatasetError(root, "no such directory")
    path = root / INFO_PATH
    if not path.is_file():
        raise DatasetError(root, f"not a LeRobot dataset: {INFO_PATH} is missing")
    try:
        info = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(root, f"{INFO_PATH} is not valid JSON ({e})") from e
    if not isinstance(info, dict):
        raise DatasetError(root, f"{INFO_PATH} is not a JSON object")
    version = info.get("codebase_version")
    if version not in (*V2_VERSIONS, V3_VERSION):
        raise DatasetError(root, f"codebase_version {version!r} is not one of v2.0, v2.1, v3.0")
    fps = info.get("fps")
    if isinstance(fps, bool) or not isinstance(fps, int | float) or not 0 < fps < math.inf:
        raise DatasetError(root, f"{INFO_PATH} has no positive fps (got {fps!r})")
    if not isinstance(info.get("features", {}), dict):
        raise DatasetError(root, f"{INFO_PATH}: features is not a JSON object")
    return info


def episode_records(root: Path, info: dict[str, Any]) -> list[dict[str, Any]]:
    """The episode metadata rows as lerobot reads them (v3.0: the episode table in file order;
    v2.x: episodes.jsonl sorted by episode_index), each with an int `episode_index` and `length`.

    An episode listed twice, or a count other than info.json's `total_episodes`, is an error.
    """
    version = info["codebase_version"]
    rows = _v3_rows(root) if version == V3_VERSION else _v2_rows(root, version)
    records: list[dict[str, Any]] = []
    seen: set[int] = set()
    for where, row in rows:
        try:
            record = {
                **row,
                "episode_index": int(row["episode_index"]),
                "length": int(row["length"]),
            }
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(
                root, f"{where} has no episode_index and length ({reason(e)})"
            ) from e
        if record["episode_index"] in seen:
            raise DatasetError(
                root, "listed twice in the episode metadata", record["episode_index"]
            )
        if version == V3_VERSION and record["episode_index"] != len(records):
            # lerobot indexes its v3.0 episode table by episode (`meta.episodes[ep_idx]`)
            raise DatasetError(
                root,
                f"{where} is episode {record['episode_index']}, but lerobot reads row "
                f"{len(records)} of the episode table as episode {len(records)} (the table is "
                "out of order or has a gap)",
                record["episode_index"],
            )
        seen.add(record["episode_index"])
        records.append(record)
    if version in V2_VERSIONS:
        records.sort(key=lambda r: r["episode_index"])
    total = info.get("total_episodes")
    if total is not None and total != len(records):
        raise DatasetError(
            root, f"{INFO_PATH} says {total} episodes but the episode metadata lists {len(records)}"
        )
    return records


def _v2_rows(root: Path, version: str) -> list[tuple[str, Any]]:
    path = root / LEGACY_EPISODES_PATH
    if not path.is_file():
        raise DatasetError(
            root, f"not a complete {version} dataset: {LEGACY_EPISODES_PATH} is missing"
        )
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as e:
        raise DatasetError(root, f"{LEGACY_EPISODES_PATH} is not UTF-8 text ({e})") from e
    rows = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        where = f"{LEGACY_EPISODES_PATH} line {n}"
        try:
            row = json.loads(line)
        except json.JSONDecodeError as e:
            raise DatasetError(root, f"{where} is not JSON ({e})") from e
        if not isinstance(row, dict):
            raise DatasetError(root, f"{where} is not a JSON object")
        rows.append((where, row))
    return rows


def _v3_rows(root: Path) -> list[tuple[str, Any]]:
    files = sorted((root / EPISODES_DIR).glob("*/*.parquet"))
    if not files:
        raise DatasetError(root, f"not a complete v3.0 dataset: {EPISODES_DIR} is missing")
    rows = []
    for path in files:
        rel = path.relative_to(root).as_posix()
        try:
            names = pq.read_schema(path).names
            table = pq.read_table(path, columns=[c for c in names if not c.startswith("stats/")])
        except (pa.ArrowException, OSError) as e:
            raise DatasetError(root, f"cannot read {rel} ({e})") from e
        rows += [(f"{rel} row {i}", row) for i, row in enumerate(table.to_pylist())]
    return rows


def open_dataset(root: str | Path) -> LocalDataset:
    """Read a local dataset's metadata; a path that is not a complete dataset is a DatasetError."""
    root = _resolve(root)
    info = read_info(root)
    features = info.get("features")
    if not features or not all(isinstance(f, dict) and "dtype" in f for f in features.values()):
        raise DatasetError(root, f"{INFO_PATH} has no features (each an object with a dtype)")
    if STATE_KEY not in features:
        raise DatasetError(root, f"no {STATE_KEY} feature (the value model needs the robot state)")
    shape = features[STATE_KEY].get("shape")
    if not (
        isinstance(shape, list | tuple)
        and shape
        and all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in shape)
    ):
        raise DatasetError(
            root, f"{INFO_PATH}: {STATE_KEY} has no shape (a list of positive sizes; got {shape!r})"
        )
    version = info["codebase_version"]
    if version == V3_VERSION and not (root / DEFAULT_TASKS_PATH).is_file():
        raise DatasetError(root, f"not a complete v3.0 dataset: {DEFAULT_TASKS_PATH} is missing")
    video_keys = [k for k, f in features.items() if f["dtype"] == "video"]
    ref = _v3_ref if version == V3_VERSION else _v2_ref
    episodes = []
    for record in episode_records(root, info):
        try:
            episodes.append(ref(root, info, video_keys, record))
        except (AttributeError, KeyError, IndexError, TypeError, ValueError) as e:
            raise DatasetError(
                root, f"cannot read the episode metadata ({reason(e)})", record["episode_index"]
            ) from e
    return LocalDataset(
        root, version, float(info["fps"]), info.get("robot_type"), features, tuple(episodes)
    )


def _outcome(record: dict) -> str | None:
    if isinstance(record.get("outcome"), str) and record["outcome"] in ("success", "failure"):
        return record["outcome"]
    if isinstance(record.get("success"), bool):
        return "success" if record["success"] else "failure"
    return None


def _v2_ref(root: Path, info: dict, video_keys: list[str], record: dict) -> EpisodeRef:
    index = record["episode_index"]
    chunk = index // int(info["chunks_size"])
    videos = {
        key: VideoSegment(
            root
            / info["video_path"].format(episode_chunk=chunk, video_key=key, episode_index=index)
        )
        for key in video_keys
    }
    return EpisodeRef(
        episode_index=index,
        length=record["length"],
        tasks=tuple(record.get("tasks") or ()),
        outcome=_outcome(record),
        data_path=root / info["data_path"].format(episode_chunk=chunk, episode_index=index),
        videos=videos,
    )


def _v3_ref(root: Path, info: dict, video_keys: list[str], record: dict) -> EpisodeRef:
    videos = {}
    for key in video_keys:
        if record.get(f"videos/{key}/chunk_index") is None:
            continue  # no video of this camera for this episode: reported when it is read
        path = info["video_path"].format(
            video_key=key,
            chunk_index=record[f"videos/{key}/chunk_index"],
            file_index=record[f"videos/{key}/file_index"],
        )
        videos[key] = VideoSegment(
            root / path,
            float(record[f"videos/{key}/from_timestamp"]),
            float(record[f"videos/{key}/to_timestamp"]),
        )
    data_path = info["data_path"].format(
        chunk_index=record["data/chunk_index"], file_index=record["data/file_index"]
    )
    return EpisodeRef(
        episode_index=record["episode_index"],
        length=record["length"],
        tasks=tuple(record.get("tasks") or ()),
        outcome=_outcome(record),
        data_path=root / data_path,
        videos=videos,
        frames=(int(record["dataset_from_index"]), int(record["dataset_to_index"]))
        if record.get("dataset_from_index") is not None
        and record.get("dataset_to_index") is not None
        else None,
    )


def read_lerobot_episodes(dataset_root: str | Path) -> dict[int, EpisodeInfo]:
    """Episode durations (`length / fps`) of a local dataset, by episode index, in order, with
    the outcome the dataset records (`recorded_outcomes`) or None.

    LeRobot records no source, so that is None (the feature store's episode table sets it). Only
    info.json and the episode metadata are read, and the frame tables' success and reward columns
    where the metadata records no outcome.
    """
    root = _resolve(dataset_root)
    info = read_info(root)
    fps = info["fps"]
    records = sorted(episode_records(root, info), key=lambda r: r["episode_index"])
    outcomes = recorded_outcomes(root, info, records)
    return {
        r["episode_index"]: EpisodeInfo(
            r["episode_index"], r["length"] / fps, outcome=outcomes[r["episode_index"]]
        )
        for r in records
    }


def frame_outcome(success: np.ndarray | None, reward: np.ndarray | None) -> str | None:
    """An episode's outcome read from its frames, for a dataset whose metadata records none.

    `next.success` (gym's and lerobot-eval's per-frame flag, set once the task is done): a
    success when any frame has it, else a failure. Without it, a sparse `next.reward` (every
    value 0 or 1: HIL-SERL's `gym_manipulator` records 1 on the frame that succeeds): a success
    when any frame's reward is 1, else a failure. A dense reward (any other value) says nothing
    about the outcome: None.
    """
    if success is not None and len(success):
        return "success" if np.any(success) else "failure"
    if reward is not None and len(reward) and np.all((reward == 0) | (reward == 1)):
        return "success" if np.any(reward == 1) else "failure"
    return None


def recorded_outcomes(
    dataset_root: str | Path, info: dict | None = None, records: list[dict] | None = None
) -> dict[int, str | None]:
    """Each episode's outcome as the dataset records it: the episode metadata's `outcome` or
    `success` where it has one, else `frame_outcome` of its `next.success` / `next.reward`
    frames (read only where some episode needs them and the dataset has those features)."""
    root = _resolve(dataset_root)
    info = read_info(root) if info is None else info
    records = episode_records(root, info) if records is None else records
    out = {r["episode_index"]: _outcome(r) for r in records}
    keys = [k for k in (SUCCESS_KEY, REWARD_KEY) if k in info.get("features", {})]
    if not keys or all(v is not None for v in out.values()):
        return out
    cols = _columns(root, ["episode_index", *keys])
    episode = cols["episode_index"]
    order = np.argsort(episode, kind="stable")
    bounds = np.searchsorted(episode[order], list(out))
    ends = np.searchsorted(episode[order], list(out), side="right")
    for (e, known), a, b in zip(out.items(), bounds, ends, strict=True):
        if known is None:
            rows = order[a:b]
            out[e] = frame_outcome(
                cols[SUCCESS_KEY][rows] > 0.5 if SUCCESS_KEY in cols else None,
                cols[REWARD_KEY][rows] if REWARD_KEY in cols else None,
            )
    return out


def _columns(root: Path, names: list[str]) -> dict[str, np.ndarray]:
    """Scalar (or one-element list) columns of every frame table, as float64 / int64 arrays."""
    files = sorted(
        root / p for p in glob.glob(f"{DATA_DIR}/**/*.parquet", root_dir=root, recursive=True)
    )
    if not files:
        raise DatasetError(root, f"no frame tables ({DATA_DIR}/**/*.parquet)")
    parts: dict[str, list[np.ndarray]] = {k: [] for k in names}
    for path in files:
        rel = path.relative_to(root)
        try:
            missing = [c for c in names if c not in pq.read_schema(path).names]
            if missing:
                raise DatasetError(root, f"{rel} lacks column(s) {', '.join(missing)}")
            table = pq.read_table(path, columns=names)
        except (pa.ArrowException, OSError) as e:
            raise DatasetError(root, f"cannot read {rel} ({e})") from e
        for k in names:
            parts[k].append(_scalar(table[k]))
    return {k: np.concatenate(v) for k, v in parts.items()}


def _scalar(column: pa.ChunkedArray) -> np.ndarray:
    """A scalar or one-element-list column as a flat array (its first element per row)."""
    array = column.combine_chunks()
    if _is_list(array.type):
        array = array.flatten()
    values = np.asarray(array.to_numpy(zero_copy_only=False))
    values = values.astype(np.int64 if values.dtype.kind in "iu" else np.float64)
    return values.reshape(len(column), -1)[:, 0] if len(column) else values


def read_frame_table(dataset_root: str | Path) -> dict[str, Any]:
    """A dataset's frame table: every frame of every `data/**/*.parquet` file.

    Returns `index`, `episode_index`, `frame_index` (int64), `timestamp` (float64), `takeover`
    (bool; all False where the dataset has none of the `TAKEOVER_KEYS` features), sorted
    by (episode_index, frame_index), plus `fps` (float) and `takeover_key` (None without a flag).
    Every file must have those columns; the table must hold frames, no index twice, and each
    episode's frame_index must be 0, 1, ..., n-1. The files are found as lerobot's loader finds
    them (a glob of the data directory), not through the episode metadata.
    """
    root = _resolve(dataset_root)
    info = read_info(root)
    features = info.get("features", {})
    key = next((k for k in TAKEOVER_KEYS if k in features), None)
    cols = _columns(root, [*FRAME_KEYS, "timestamp"] + ([key] if key is not None else []))
    out = {k: cols[k].astype(np.int64) for k in FRAME_KEYS}
    out["timestamp"] = cols["timestamp"].astype(np.float64)
    out["takeover"] = cols[key] > 0.5 if key is not None else np.zeros(len(out["index"]), bool)
    if not len(out["index"]):
        raise DatasetError(root, "the frame tables hold no frames")
    order = np.lexsort((out["frame_index"], out["episode_index"]))
    out = {k: v[order] for k, v in out.items()}
    _check_frame_table(root, out)
    return {**out, "fps": float(info["fps"]), "takeover_key": key}


def _check_frame_table(root: Path, t: dict[str, np.ndarray]) -> None:
    if len(np.unique(t["index"])) != len(t["index"]):
        raise DatasetError(root, "the frame tables repeat an index")
    ep, fi = t["episode_index"], t["frame_index"]  # sorted by episode: each one contiguous
    new = np.concatenate([[True], ep[1:] != ep[:-1]])
    starts = np.flatnonzero(new)
    expected = np.arange(len(ep)) - starts[np.cumsum(new) - 1]
    bad = np.flatnonzero(fi != expected)
    if bad.size:
        raise DatasetError(root, "frame_index is not 0, 1, ..., n-1", int(ep[bad[0]]))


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
    """The per-frame parquet columns of a dataset's episodes, reading each data file once.

    What is read is checked, so that no bad frame reaches a store silently: the columns are
    there with numbers of the right kind (the state as wide as info.json says), no value is
    missing, frames are in order with increasing finite timestamps, a v3.0 episode's frames are
    the `index` range its episode table gives, and the state is finite (NaN or infinite states
    refuse the episode). Each problem is an EpisodeError that names the data file.
    """

    def __init__(self, dataset: LocalDataset):
        self.dataset = dataset
        self._path: Path | None = None
        self._table: pa.Table | None = None
        names = [STATE_KEY, SUCCESS_KEY, REWARD_KEY, *TAKEOVER_KEYS]
        self.columns = ["timestamp", "frame_index", "index", "episode_index"] + [
            k for k in names if k in dataset.features
        ]

    def read(self, episode: EpisodeRef) -> dict[str, np.ndarray]:
        """timestamp, frame_index, index, state, and takeover / success / reward where present."""
        root, index = self.dataset.root, episode.episode_index
        rel = episode.data_path.relative_to(root).as_posix()
        if not episode.data_path.is_file():
            raise EpisodeError(root, f"data file {rel} is missing", index)
        if self._path != episode.data_path:
            self._table = self._load(episode, rel)
            self._path = episode.data_path
        table = self._table
        if self.dataset.version == V3_VERSION:  # one file holds many episodes
            table = table.filter(pc.equal(table["episode_index"], index))
        width = self.dataset.state_dim
        for name in table.column_names:
            row = _first_null(table[name])
            if row is not None:
                raise EpisodeError(
                    root, f"{name} is missing (null) at row {row} of the episode in {rel}", index
                )
            if name == STATE_KEY and (row := _wrong_length(table[name], width)) is not None:
                raise EpisodeError(
                    root,
                    f"{STATE_KEY} has {row[1]} values at row {row[0]} of the episode in {rel}, "
                    f"{INFO_PATH} says {width}",
                    index,
                )
        cols = {
            "timestamp": _scalar(table["timestamp"]).astype(np.float64),
            "frame_index": _scalar(table["frame_index"]),
            "index": _scalar(table["index"]),
            "state": _matrix(table[STATE_KEY], width),
        }
        key = self.dataset.takeover_key
        if key is not None:
            cols["takeover"] = _flag(table[key])
        if SUCCESS_KEY in table.column_names:
            cols["success"] = _flag(table[SUCCESS_KEY])
        if REWARD_KEY in table.column_names:
            cols["reward"] = _scalar(table[REWARD_KEY]).astype(np.float64)
        _check_frames(self.dataset, episode, cols, rel)
        return cols

    def _load(self, episode: EpisodeRef, rel: str) -> pa.Table:
        """The data file's columns, after its schema is checked against what is read."""
        root, index = self.dataset.root, episode.episode_index
        try:
            schema = pq.read_schema(episode.data_path)
            missing = [c for c in self.columns if c not in schema.names]
            if missing:
                declared = all(c in self.dataset.features for c in missing)
                raise EpisodeError(
                    root,
                    f"{rel} lacks column(s) {', '.join(missing)}"
                    + (f", which {INFO_PATH} declares" if declared else ""),
                    index,
                )
            for name in self.columns:
                problem = _type_problem(name, schema.field(name).type, self.dataset.state_dim)
                if problem:
                    raise EpisodeError(root, f"{name} in {rel} {problem}", index)
            return pq.read_table(episode.data_path, columns=self.columns)
        except (pa.ArrowException, OSError) as e:
            raise EpisodeError(root, f"cannot read {rel} ({e})", index) from e


# What each per-frame column read must hold: the frame keys integers and timestamps numbers, one
# per frame; rewards numbers and flags bools or numbers, each a scalar or a one-element list;
# the state a list of numbers as long as info.json's shape (or one number when that is 1).
_INTEGERS, _NUMBERS, _FLAGS = "integers", "numbers", "flags (bools or numbers)"
_KINDS = {
    "timestamp": _NUMBERS,
    "frame_index": _INTEGERS,
    "index": _INTEGERS,
    "episode_index": _INTEGERS,
    STATE_KEY: _NUMBERS,
    REWARD_KEY: _NUMBERS,
    SUCCESS_KEY: _FLAGS,
    **dict.fromkeys(TAKEOVER_KEYS, _FLAGS),
}


def _is_list(t: pa.DataType) -> bool:
    return pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t)


def _type_problem(name: str, t: pa.DataType, width: int) -> str | None:
    """Why a column of type t cannot be read as `name`, or None."""
    if name == STATE_KEY and not _is_list(t) and width != 1:
        return f"is one {t} per frame, not a list of {width} numbers as {INFO_PATH} says"
    if name == STATE_KEY and pa.types.is_fixed_size_list(t) and t.list_size != width:
        return f"has {t.list_size} values per frame, {INFO_PATH} says {width}"
    kind = _KINDS[name]
    if name in ("timestamp", *FRAME_KEYS) and _is_list(t):
        return f"holds {t}, not one number per frame"
    value = t.value_type if _is_list(t) else t
    if pa.types.is_integer(value):
        return None
    if kind != _INTEGERS and pa.types.is_floating(value):
        return None
    if kind == _FLAGS and pa.types.is_boolean(value):
        return None
    return f"holds {t}, not {kind}"


def _first_null(column: pa.ChunkedArray) -> int | None:
    """The first row whose value is null, or None."""
    if column.null_count == 0:
        return None
    return int(np.argmax(column.is_null().to_numpy(zero_copy_only=False)))


def _wrong_length(column: pa.ChunkedArray, width: int) -> tuple[int, int] | None:
    """(row, length) of the first list of a list column whose length is not width, or None."""
    if not _is_list(column.type) or pa.types.is_fixed_size_list(column.type):
        return None
    lengths = pc.list_value_length(column.combine_chunks()).to_numpy(zero_copy_only=False)
    wrong = np.flatnonzero(lengths != width)
    return (int(wrong[0]), int(lengths[wrong[0]])) if wrong.size else None


def _matrix(column: pa.ChunkedArray, width: int) -> np.ndarray:
    """A fixed-size-list (or scalar) column as a float [n, width] array."""
    array = column.combine_chunks()
    if _is_list(array.type):
        array = array.flatten()
    return np.asarray(array.to_numpy(zero_copy_only=False), dtype=np.float32).reshape(
        len(column), width
    )


def _flag(column: pa.ChunkedArray) -> np.ndarray:
    """A bool, int or float flag column (scalar or a one-element list per frame) as bool [n]."""
    return _scalar(column).astype(np.float64) > 0.5


def _check_frames(
    dataset: LocalDataset, episode: EpisodeRef, cols: dict[str, np.ndarray], rel: str
) -> None:
    root, index = dataset.root, episode.episode_index
    n = len(cols["timestamp"])
    if n == 0:
        raise EpisodeError(root, f"{rel} has no frames for this episode", index)
    if n != episode.length:
        raise EpisodeError(
            root,
            f"{rel} has {n} frames of this episode, the episode metadata says {episode.length}",
            index,
        )
    if not np.array_equal(cols["frame_index"], np.arange(n)):
        raise EpisodeError(
            root, f"frame_index is not 0, 1, ..., n-1 in the row order of {rel}", index
        )
    if episode.frames is not None and not np.array_equal(cols["index"], np.arange(*episode.frames)):
        first, last = int(cols["index"][0]), int(cols["index"][-1])
        raise EpisodeError(
            root,
            f"{rel} holds this episode's frames at index {first} to {last}, but the episode "
            f"table says dataset_from_index {episode.frames[0]}, dataset_to_index "
            f"{episode.frames[1]}",
            index,
        )
    ts = cols["timestamp"]
    if not np.all(np.isfinite(ts)):
        k = int(np.argmin(np.isfinite(ts)))
        raise EpisodeError(root, f"timestamp is NaN or infinite at frame {k} in {rel}", index)
    if np.any(np.diff(ts) <= 0):
        k = int(np.argmax(np.diff(ts) <= 0)) + 1
        raise EpisodeError(root, f"timestamps do not increase at frame {k} in {rel}", index)
    finite = np.isfinite(cols["state"]).all(axis=1)
    if not finite.all():
        k = int(np.argmin(finite))
        raise EpisodeError(
            root,
            f"{STATE_KEY} is NaN or infinite at frame {k} in {rel} "
            f"({int((~finite).sum())} of {n} frames)",
            index,
        )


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
