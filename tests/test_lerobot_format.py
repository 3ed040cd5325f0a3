"""vfjax.formats.lerobot, the one LeRobot reader: lerobot 0.4.4's layout (constants pinned to
lerobot's), v3.0 episodes equal to what lerobot's own metadata reader reads, v2.x as lerobot's
legacy loader reads it, the frame table, and every kind of incomplete dataset named."""

import json
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from conftest import SHARED

from vfjax.formats import lerobot as LR
from vfjax.formats.annotations import EpisodeInfo
from vfjax.formats.lerobot import DatasetError, read_frame_table, read_lerobot_episodes

G1 = SHARED / "datasets" / "g1_pick_bottle_v21"
LAYOUT = (
    "INFO_PATH",
    "EPISODES_DIR",
    "DEFAULT_TASKS_PATH",
    "LEGACY_EPISODES_PATH",
    "DATA_DIR",
)


def _lerobot():
    """lerobot (the torch extra), offline: these tests must never reach a hub."""
    pytest.importorskip("torch")
    pytest.importorskip("av")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
    return pytest.importorskip("lerobot")


@pytest.fixture(scope="module")
def lerobot_written(tmp_path_factory):
    """v3.0 datasets written by lerobot's own writer: one file of each kind, and one file per
    episode over three chunk directories."""
    _lerobot()
    import tiny_lerobot as tiny

    base = tmp_path_factory.mktemp("v30")
    return (
        tiny.write_v30(base / "one", lengths=(20, 30, 40), size=(16, 16)),
        tiny.write_v30(base / "split", lengths=(12, 15, 9, 11, 8), size=(16, 16), split_files=True),
    )


# ---------------------------------------------------------------- the layout, against lerobot


@pytest.mark.torch
def test_layout_constants_are_lerobots():
    _lerobot()
    from lerobot.datasets import lerobot_dataset, utils
    from lerobot.datasets.v30 import convert_dataset_v21_to_v30 as convert

    for name in LAYOUT:
        assert getattr(LR, name) == getattr(utils, name), name
    assert LR.CODEBASE_VERSION == lerobot_dataset.CODEBASE_VERSION == LR.V3_VERSION
    assert LR.V21 == convert.V21 and LR.V21 in LR.V2_VERSIONS
    # the templates lerobot fills from the episode table: what open_dataset formats
    assert utils.DEFAULT_DATA_PATH.startswith(LR.DATA_DIR + "/")
    assert utils.DEFAULT_EPISODES_PATH.startswith(LR.EPISODES_DIR + "/")


@pytest.mark.torch
def test_v30_episodes_are_what_lerobots_metadata_reads(lerobot_written):
    import tiny_lerobot as tiny
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    for root in lerobot_written:
        expected = tiny.lerobot_episodes(root)
        assert tiny.vfjax_episodes(root) == expected
        meta = LeRobotDatasetMetadata(f"local/{root.name}", root=root)
        info = LR.read_info(root)
        # every row of the episode table, every column but the stats, value for value
        assert LR.episode_records(root, info) == [
            dict(meta.episodes[i]) for i in range(len(meta.episodes))
        ]
        ds = LR.open_dataset(root)
        assert (ds.version, ds.fps, ds.robot_type) == (
            meta.info["codebase_version"],
            meta.fps,
            meta.robot_type,
        )
        assert ds.video_keys == tuple(meta.video_keys)
        assert read_lerobot_episodes(root) == {
            e: EpisodeInfo(e, n / meta.fps) for e, n, *_ in expected
        }
    split = [e[3] for e in tiny.vfjax_episodes(lerobot_written[1])]
    assert len(set(split)) == 5 and len({p.parent for p in split}) == 3  # the split really split


@pytest.mark.torch
def test_v30_frame_table_is_lerobots(lerobot_written):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    for root in lerobot_written:
        frames = read_frame_table(root)
        table = LeRobotDataset(f"local/{root.name}", root=root).hf_dataset.data.table
        order = np.lexsort((table["frame_index"].to_numpy(), table["episode_index"].to_numpy()))
        for k in ("index", "episode_index", "frame_index", "timestamp"):
            np.testing.assert_array_equal(frames[k], table[k].to_numpy()[order])
        flag = np.asarray(table["intervention"].to_pylist(), bool).reshape(-1)[order]
        np.testing.assert_array_equal(frames["takeover"], flag)
        assert frames["takeover_key"] == "intervention" and frames["fps"] == 10.0
        meta = LeRobotDatasetMetadata(f"local/{root.name}", root=root)
        for row in range(len(meta.episodes)):  # the episode table's frame ranges
            ep = meta.episodes[row]
            got = frames["index"][frames["episode_index"] == ep["episode_index"]]
            np.testing.assert_array_equal(
                got, np.arange(ep["dataset_from_index"], ep["dataset_to_index"])
            )


@pytest.mark.torch
def test_v2_episodes_are_what_lerobots_legacy_loader_reads(tmp_path):
    _lerobot()
    import tiny_lerobot as tiny
    from lerobot.datasets.v30.convert_dataset_v21_to_v30 import legacy_load_episodes

    roots = [tiny.write_v2(tmp_path / v, version=v, lengths=(7, 9, 5)) for v in ("v2.0", "v2.1")]
    if (G1 / "meta" / "info.json").is_file():
        roots.append(G1)
    for root in roots:
        root = root.resolve()
        info = json.loads((root / "meta" / "info.json").read_text())
        legacy = legacy_load_episodes(root)
        ds = LR.open_dataset(root)
        assert [e.episode_index for e in ds.episodes] == list(legacy)
        for e in ds.episodes:
            record = legacy[e.episode_index]
            assert (e.length, e.tasks) == (record["length"], tuple(record["tasks"]))
            chunk = e.episode_index // info["chunks_size"]
            assert e.data_path == root / info["data_path"].format(
                episode_chunk=chunk, episode_index=e.episode_index
            )
            for key, video in e.videos.items():
                assert (video.start_s, video.end_s) == (0.0, None)
                assert video.path == root / info["video_path"].format(
                    episode_chunk=chunk, video_key=key, episode_index=e.episode_index
                )
            assert e.data_path.is_file() and all(v.path.is_file() for v in e.videos.values())


# ---------------------------------------------------------------- the real v2.1 dataset


def _g1() -> Path:
    if not (G1 / "meta" / "info.json").is_file():
        pytest.skip(f"the shared v2.1 dataset is not at {G1} (set VFJAX_SHARED)")
    return G1


def test_the_real_v21_dataset_reads_as_before():
    root = _g1().resolve()
    ds = LR.open_dataset(root)
    assert (ds.version, ds.fps, ds.robot_type) == ("v2.1", 30.0, "Unitree_G1_Inspire")
    assert [e.episode_index for e in ds.episodes] == list(range(12))
    assert sum(e.length for e in ds.episodes) == 4489 and ds.episodes[0].length == 393
    first = ds.episodes[0]
    assert first.tasks == ("Pick up the yellow bottle on the table.",)
    assert first.data_path == root / "data/chunk-000/episode_000000.parquet"
    assert {k: v.path for k, v in first.videos.items()} == {
        k: root / f"videos/chunk-000/{k}/episode_000000.mp4" for k in ds.video_keys
    }
    episodes = read_lerobot_episodes(root)
    assert list(episodes) == list(range(12))
    assert episodes[0] == EpisodeInfo(0, 393 / 30)
    assert sum(e.duration_s for e in episodes.values()) == pytest.approx(4489 / 30)
    frames = read_frame_table(root)
    assert len(frames["index"]) == 4489 and frames["fps"] == 30.0
    assert frames["takeover_key"] is None and not frames["takeover"].any()
    assert {k: frames[k].dtype for k in (*LR.FRAME_KEYS, "timestamp", "takeover")} == {
        "index": np.int64,
        "episode_index": np.int64,
        "frame_index": np.int64,
        "timestamp": np.float64,
        "takeover": np.bool_,
    }


# ---------------------------------------------------------------- hand-written metadata


DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
STATE = {"observation.state": {"dtype": "float32", "shape": [2]}}


def _info(root: Path, **info) -> Path:
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / "meta" / "info.json").write_text(json.dumps({"features": STATE, **info}))
    return root


def _v30_dataset(root: Path, lengths: list[list[int]], total: int | None = None) -> Path:
    """info.json, tasks.parquet and an episode table in files of `lengths` (no data)."""
    n, first = sum(map(len, lengths)), 0
    _info(root, codebase_version="v3.0", fps=50, total_episodes=total or n, data_path=DATA_PATH)
    pq.write_table(pa.table({"task_index": [0]}), root / "meta" / "tasks.parquet")
    for i, chunk in enumerate(lengths):
        path = root / "meta" / "episodes" / "chunk-000" / f"file-{i:03d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        table = pa.table(
            {
                "episode_index": list(range(first, first + len(chunk))),
                "length": chunk,
                "tasks": [["transfer the cube"]] * len(chunk),
                "stats/length/max": chunk,  # what load_episodes leaves out
            }
        )
        pq.write_table(table, path)
        first += len(chunk)
    return root


def test_read_lerobot_episodes_v30(tmp_path):
    root = _v30_dataset(tmp_path / "ds", [[400, 350], [200]])
    assert read_lerobot_episodes(root) == {
        0: EpisodeInfo(0, 8.0),
        1: EpisodeInfo(1, 7.0),
        2: EpisodeInfo(2, 4.0),
    }
    root = root.resolve()
    (record, *_) = LR.episode_records(root, LR.read_info(root))
    assert record == {"episode_index": 0, "length": 400, "tasks": ["transfer the cube"]}


def test_read_lerobot_episodes_v20_jsonl(tmp_path):
    _info(tmp_path, codebase_version="v2.0", fps=10)
    (tmp_path / "meta" / "episodes.jsonl").write_text(
        '{"episode_index": 1, "length": 25}\n\n{"episode_index": 0, "length": 10}\n'
    )
    assert read_lerobot_episodes(tmp_path) == {0: EpisodeInfo(0, 1.0), 1: EpisodeInfo(1, 2.5)}


def _twice_v2(root: Path) -> Path:
    _info(root, codebase_version="v2.1", fps=10)
    (root / "meta" / "episodes.jsonl").write_text(
        '{"episode_index": 0, "length": 5}\n{"episode_index": 3, "length": 4}\n'
        '{"episode_index": 3, "length": 6}\n'
    )
    return root


def _twice_v3(root: Path) -> Path:
    _v30_dataset(root, [[10, 20]], total=3)
    path = root / "meta" / "episodes" / "chunk-001" / "file-000.parquet"
    path.parent.mkdir()
    pq.write_table(pa.table({"episode_index": [1], "length": [5]}), path)  # episode 1 again
    return root


def _bad_jsonl(root: Path) -> Path:
    _info(root, codebase_version="v2.1", fps=10)
    (root / "meta" / "episodes.jsonl").write_text('{"episode_index": 0, "length": 5}\n{"len": 3}\n')
    return root


@pytest.mark.parametrize(
    ("make", "phrase"),
    [
        (lambda root: root, "no such directory"),
        (lambda root: root.mkdir() or root, "meta/info.json is missing"),
        (lambda root: _v30_dataset(root, [[10, 20]], total=3), "says 3 episodes but .* lists 2"),
        (lambda root: _v30_dataset(root, []), "not a complete v3.0 dataset: meta/episodes is"),
        (lambda root: _info(root, codebase_version="v2.1", fps=30), "meta/episodes.jsonl is"),
        (lambda root: _info(root, codebase_version="v1.6", fps=30), "'v1.6' is not one of"),
        (lambda root: _info(root, fps=30), "codebase_version None is not one of"),
        (lambda root: _info(root, codebase_version="v2.1"), "no positive fps \\(got None\\)"),
        (lambda root: _info(root, codebase_version="v3.0", fps=True), "fps \\(got True\\)"),
        (lambda root: _info(root, codebase_version="v3.0", fps=0), "fps \\(got 0\\)"),
        (lambda root: _info(root, codebase_version="v3.0", fps=-30), "fps \\(got -30\\)"),
        (lambda root: _info(root, codebase_version="v3.0", fps="30"), "fps \\(got '30'\\)"),
        (_twice_v2, "episode 3: listed twice in the episode metadata"),
        (_twice_v3, "episode 1: listed twice in the episode metadata"),
        (_bad_jsonl, "meta/episodes.jsonl line 2 has no episode_index and length"),
    ],
)
def test_an_incomplete_dataset_is_named(tmp_path, make, phrase):
    root = make(tmp_path / "ds")
    for read in (read_lerobot_episodes, LR.open_dataset):
        with pytest.raises(DatasetError, match=phrase) as e:
            read(root)
        assert str(e.value).startswith(f"dataset {root.resolve()}")


def test_open_dataset_names_what_extraction_needs(tmp_path):
    root = _v30_dataset(tmp_path / "ds", [[10]])
    with pytest.raises(DatasetError, match=r"episode 0: cannot read the episode metadata .*data/"):
        LR.open_dataset(root)  # the episode table has no data/chunk_index column
    (root / "meta" / "tasks.parquet").unlink()
    with pytest.raises(DatasetError, match=r"meta/tasks\.parquet is missing"):
        LR.open_dataset(root)
    _info(
        root,
        codebase_version="v3.0",
        fps=50,
        data_path=DATA_PATH,
        features={"action": {"dtype": "float32"}},
    )
    with pytest.raises(DatasetError, match=r"no observation\.state feature"):
        LR.open_dataset(root)
    _info(root, codebase_version="v3.0", fps=50, data_path=DATA_PATH, features={})
    with pytest.raises(DatasetError, match=r"meta/info\.json has no features"):
        LR.open_dataset(root)
    assert read_lerobot_episodes(root) == {0: EpisodeInfo(0, 0.2)}  # durations need neither


# ---------------------------------------------------------------- the frame table


def _frames(root: Path, files: dict[str, dict], **info) -> Path:
    _info(root, codebase_version="v2.1", fps=10, **info)
    for name, columns in files.items():
        path = root / "data" / "chunk-000" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), path)
    return root


def _episode(e: int, n: int, first: int, flag=None) -> dict:
    columns = {
        "index": np.arange(first, first + n),
        "episode_index": np.full(n, e),
        "frame_index": np.arange(n),
        "timestamp": np.arange(n, dtype=np.float32) / 10,
    }
    if flag is not None:
        columns["is_intervention"] = pa.array([[bool(f)] for f in flag], pa.list_(pa.bool_(), 1))
    return columns


def test_frame_table_sorted_with_the_takeover_flag(tmp_path):
    features = {"is_intervention": {"dtype": "bool", "shape": [1]}}
    root = _frames(
        tmp_path,
        {
            "episode_000001.parquet": _episode(1, 3, 4, flag=[0, 1, 1]),
            "episode_000000.parquet": _episode(0, 4, 0, flag=[0, 0, 0, 1]),
        },
        features=features,
    )
    frames = read_frame_table(root)
    assert frames["takeover_key"] == "is_intervention" and frames["fps"] == 10.0
    np.testing.assert_array_equal(frames["index"], np.arange(7))
    np.testing.assert_array_equal(frames["episode_index"], [0, 0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(frames["takeover"], [0, 0, 0, 1, 0, 1, 1])


@pytest.mark.parametrize(
    ("files", "phrase"),
    [
        ({}, "no frame tables \\(data/\\*\\*/\\*.parquet\\)"),
        ({"a.parquet": _episode(0, 0, 0)}, "the frame tables hold no frames"),
        ({"a.parquet": _episode(0, 3, 0), "b.parquet": _episode(1, 2, 2)}, "repeat an index"),
        (
            {"a.parquet": {**_episode(0, 3, 0), "frame_index": np.array([0, 2, 3])}},
            "episode 0: frame_index is not 0, 1, ..., n-1",
        ),
        (
            {"a.parquet": {k: v for k, v in _episode(0, 3, 0).items() if k != "timestamp"}},
            "data/chunk-000/a.parquet lacks column\\(s\\) timestamp",
        ),
    ],
)
def test_frame_table_problems_are_named(tmp_path, files, phrase):
    root = _frames(tmp_path / "ds", files)
    with pytest.raises(DatasetError, match=phrase) as e:
        read_frame_table(root)
    assert str(e.value).startswith(f"dataset {root.resolve()}")


def test_frame_table_unreadable_file(tmp_path):
    root = _frames(tmp_path / "ds", {})
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "data" / "chunk-000" / "a.parquet").write_bytes(b"not parquet")
    with pytest.raises(DatasetError, match=r"cannot read data/chunk-000/a\.parquet"):
        read_frame_table(root)
