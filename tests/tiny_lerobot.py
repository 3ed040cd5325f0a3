"""Tiny LeRobot datasets for the extraction tests, with known content.

`write_v30` uses lerobot's own writer (LeRobotDataset.create + add_frame + save_episode), in one
data, video and episode-table file or (`split_files`) one file per episode over several chunks.
`write_v2` writes the documented v2.0 / v2.1 layout (lerobot 0.4.4 can no longer write it): an
info.json with path templates, episodes.jsonl, tasks.jsonl, one parquet and one mp4 per episode
and camera, encoded with PyAV in the codec asked for.

Frame k of episode e has state (e, k, sin k, cos k) and a bright square whose position moves
with k, so features differ between samples; the takeover flag is on from frame 12 of odd
episodes.
"""

from __future__ import annotations

import json
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from features.scheduling import normal_scheduling

STATE_DIM = 4
TASK = "pick up the cube"


def frame(e: int, k: int, h: int, w: int) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = np.linspace(0, 255, w, dtype=np.uint8)[None, :]
    img[..., 2] = 40 * e
    y, x = (3 * k) % (h - 8), (5 * k) % (w - 8)
    img[y : y + 8, x : x + 8] = 255
    return img


def state(e: int, k: int) -> np.ndarray:
    return np.array([e, k, np.sin(k), np.cos(k)], np.float32)


def takeover(e: int, k: int) -> bool:
    return e % 2 == 1 and k >= 12


# lerobot's writer and PyAV encode in this process: as root, SVT-AV1 would leave it real-time
@normal_scheduling()
def write_v30(
    root: Path,
    lengths=(20, 30, 40),
    fps: int = 10,
    cameras=("cam_high", "cam_left_wrist"),
    size=(48, 64),
    vcodec: str = "h264",
    with_takeover: bool = True,
    split_files: bool = False,
    takeover_key: str = "intervention",
    extra: dict | None = None,  # feature name -> (dtype, fn(e, k) -> value): per-frame columns
) -> Path:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    h, w = size
    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        **{
            f"observation.images.{c}": {
                "dtype": "video",
                "shape": (h, w, 3),
                "names": ["height", "width", "channel"],
            }
            for c in cameras
        },
    }
    if with_takeover:
        features[takeover_key] = {"dtype": "bool", "shape": (1,), "names": None}
    for name, (dtype, _) in (extra or {}).items():
        features[name] = {"dtype": dtype, "shape": (1,), "names": None}
    ds = LeRobotDataset.create(
        f"local/{root.name}",
        fps=fps,
        features=features,
        root=root,
        vcodec=vcodec,
        metadata_buffer_size=1 if split_files else 10,
    )
    if split_files:  # every file "full" after one episode, two files per chunk directory
        ds.meta.update_chunk_settings(
            chunks_size=2, data_files_size_in_mb=1e-6, video_files_size_in_mb=1e-6
        )
    for e, n in enumerate(lengths):
        for k in range(n):
            item = {
                "observation.state": state(e, k),
                "action": np.zeros(STATE_DIM, np.float32),
                "task": TASK,
                **{f"observation.images.{c}": frame(e, k, h, w) for c in cameras},
            }
            if with_takeover:
                item[takeover_key] = np.array([takeover(e, k)])
            for name, (dtype, fn) in (extra or {}).items():
                item[name] = np.array([fn(e, k)], dtype=dtype)
            ds.add_frame(item)
        ds.save_episode(parallel_encoding=False)
    ds.finalize()
    return root


@normal_scheduling()
def _write_mp4(path: Path, frames: list[np.ndarray], fps: int, codec: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        stream = out.add_stream(codec, rate=fps)
        stream.height, stream.width = frames[0].shape[:2]
        stream.pix_fmt = "yuv420p"
        for img in frames:
            out.mux(stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")))
        out.mux(stream.encode())


def write_v2(
    root: Path,
    version: str = "v2.1",
    lengths=(20, 25),
    fps: int = 10,
    cameras=("cam_high",),
    size=(48, 64),
    codec: str = "mpeg4",
    video_fps: dict[int, int] | None = None,  # episode -> a wrong frame rate for its video
    video_frames: dict[int, int] | None = None,  # episode -> a wrong frame count for its video
) -> Path:
    h, w = size
    info = {
        "codebase_version": version,
        "robot_type": "tiny",
        "total_episodes": len(lengths),
        "total_frames": sum(lengths),
        "total_tasks": 1,
        "total_videos": len(lengths) * len(cameras),
        "total_chunks": 1,
        "chunks_size": 1000,
        "fps": fps,
        "splits": {"train": f"0:{len(lengths)}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
        "features": {
            "observation.state": {"dtype": "float32", "shape": [STATE_DIM], "names": None},
            **{
                f"observation.images.{c}": {
                    "dtype": "video",
                    "shape": [h, w, 3],
                    "names": ["height", "width", "channel"],
                }
                for c in cameras
            },
            **{
                k: {"dtype": d, "shape": [1], "names": None}
                for k, d in (
                    ("timestamp", "float32"),
                    ("frame_index", "int64"),
                    ("episode_index", "int64"),
                    ("index", "int64"),
                    ("task_index", "int64"),
                )
            },
        },
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info, indent=4))
    (root / "meta" / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": TASK}) + "\n")
    lines = [
        json.dumps({"episode_index": e, "tasks": [TASK], "length": n})
        for e, n in enumerate(lengths)
    ]
    (root / "meta" / "episodes.jsonl").write_text("\n".join(lines) + "\n")
    stats_name = "episodes_stats.jsonl" if version == "v2.1" else "stats.json"
    (root / "meta" / stats_name).write_text("{}\n")
    start = 0
    for e, n in enumerate(lengths):
        table = pa.table(
            {
                "observation.state": pa.array(
                    [state(e, k) for k in range(n)], pa.list_(pa.float32(), STATE_DIM)
                ),
                "timestamp": pa.array(np.arange(n, dtype=np.float32) / fps),
                "frame_index": pa.array(np.arange(n, dtype=np.int64)),
                "episode_index": pa.array(np.full(n, e, np.int64)),
                "index": pa.array(np.arange(start, start + n, dtype=np.int64)),
                "task_index": pa.array(np.zeros(n, np.int64)),
            }
        )
        start += n
        path = root / info["data_path"].format(episode_chunk=0, episode_index=e)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)
        m = (video_frames or {}).get(e, n)
        for c in cameras:
            key = f"observation.images.{c}"
            video = root / info["video_path"].format(
                episode_chunk=0, video_key=key, episode_index=e
            )
            _write_mp4(
                video, [frame(e, k, h, w) for k in range(m)], (video_fps or {}).get(e, fps), codec
            )
    return root


def lerobot_episodes(root: Path) -> list[tuple]:
    """Per episode, as lerobot's `LeRobotDatasetMetadata` reads it: (index, length, tasks, data
    file, {camera: (video file, from_timestamp, to_timestamp)}), paths under `root`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    root = Path(root).resolve()
    meta = LeRobotDatasetMetadata(f"local/{root.name}", root=root)
    out = []
    for row in range(len(meta.episodes)):
        ep = meta.episodes[row]
        videos = {
            key: (
                root / meta.get_video_file_path(row, key),
                ep[f"videos/{key}/from_timestamp"],
                ep[f"videos/{key}/to_timestamp"],
            )
            for key in meta.video_keys
        }
        out.append(
            (
                ep["episode_index"],
                ep["length"],
                tuple(ep["tasks"]),
                root / meta.get_data_file_path(row),
                videos,
            )
        )
    return out


def vfjax_episodes(root: Path) -> list[tuple]:
    """The same tuples from vfjax.formats.lerobot.open_dataset."""
    from vfjax.formats.lerobot import open_dataset

    return [
        (
            e.episode_index,
            e.length,
            e.tasks,
            e.data_path,
            {k: (v.path, v.start_s, v.end_s) for k, v in e.videos.items()},
        )
        for e in open_dataset(root).episodes
    ]
