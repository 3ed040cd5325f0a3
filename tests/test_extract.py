"""Extraction end to end on real LeRobot files: the shared v2.1 dataset (AV1), lerobot-written
v3.0 datasets (H.264), hand-written v2.0 / v2.1 ones (MPEG-4), and every kind of bad input.

That the PyTorch side imports no jax is checked on a `vf extract` process that already runs for
another reason: tests/test_extract_cli.py's killed extraction.
"""

import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

torch = pytest.importorskip("torch")
pytestmark = pytest.mark.torch

import tiny_lerobot as tiny  # noqa: E402

from features.dinov3 import dinov3_config, load_model  # noqa: E402
from features.encoders import ViewEncoder  # noqa: E402
from features.extract import DatasetSpec, Options, extract  # noqa: E402
from features.video import decode_episode  # noqa: E402
from features.views import View, ViewSet  # noqa: E402
from vfjax.formats.lerobot import DatasetError, EpisodeError, FrameTables, open_dataset  # noqa: E402
from vfjax.formats.store import IncompleteStoreError, open_store  # noqa: E402

G1 = "datasets/g1_pick_bottle_v21"
HIGH = "observation.images.cam_high"
WRIST = "observation.images.cam_left_wrist"
G1_VIEWS = ViewSet(
    (View("cam_high", HIGH), View("cam_high_roi", HIGH, (0.3, 0.2, 0.7, 0.8))), source="test"
)
TINY_VIEWS = ViewSet(
    (View("top", HIGH), View("wrist", WRIST), View("wrist_roi", WRIST, (0.25, 0.5, 0.75, 1.0))),
    source="test",
)
OPTS = Options(progress=False, batch_size=8)


def encoder(views, seed=0):
    config = dinov3_config(
        "vit-s16", hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2
    )
    model, info = load_model(None, random_init=True, seed=seed, config=config)
    return ViewEncoder(model, info, views, resolution=32)


@pytest.fixture(scope="module")
def v30(tmp_path_factory):
    """Two lerobot-written v3.0 datasets: one with a takeover flag, one without."""
    base = tmp_path_factory.mktemp("v30")
    return tiny.write_v30(base / "rollouts"), tiny.write_v30(
        base / "demos", lengths=(25, 35), with_takeover=False
    )


def stride_points(timestamps, stride):
    return int(np.floor((timestamps[-1] - timestamps[0]) / stride + 1e-6)) + 1


def test_real_v21_av1_dataset(shared_dir, tmp_path):
    root = shared_dir / G1
    report = extract(
        str(tmp_path / "store"), [DatasetSpec(root)], G1_VIEWS, encoder(G1_VIEWS), OPTS
    )
    store = open_store(tmp_path / "store")
    data = store.load()
    assert store.n_episodes == 12 and store.n_rows == len(data["features"])
    assert set(data) == {
        "features",
        "state",
        "episode",
        "index",
        "frame_index",
        "timestamp",
        "time_frac",
    }
    assert (
        np.isfinite(data["features"].astype(np.float32)).all() and data["features"].shape[1] == 64
    )
    assert len(np.unique(data["features"][:, 0])) > 10  # the features follow the images
    for e in range(12):
        parquet = pq.read_table(root / f"data/chunk-000/episode_{e:06d}.parquet").to_pydict()
        rows = slice(
            store.episodes["first_row"][e],
            store.episodes["first_row"][e] + store.episodes["n_rows"][e],
        )
        ts = np.asarray(parquet["timestamp"])
        assert store.episodes["n_rows"][e] == stride_points(ts, 0.5)
        assert store.episodes["n_frames"][e] == len(ts) and store.episodes["episode_index"][e] == e
        frames = data["frame_index"][rows]
        np.testing.assert_array_equal(frames, 15 * np.arange(len(frames)))  # 0.5 s at 30 fps
        assert np.all(np.diff(data["timestamp"][rows]) > 0)
        assert data["time_frac"][rows][0] == 0 and 0.95 < data["time_frac"][rows][-1] <= 1
        np.testing.assert_array_equal(
            data["state"][rows], np.asarray(parquet["observation.state"], np.float32)[frames]
        )
        np.testing.assert_array_equal(data["index"][rows], np.asarray(parquet["index"])[frames])
        assert np.all(data["episode"][rows] == e)
    meta = store.meta
    assert (
        meta["encoder"]["random_init"]
        and meta["encoder"]["token"] == "cls"
        and meta["encoder"]["resolution"] == 32
    )
    assert [v["name"] for v in meta["views"]] == ["cam_high", "cam_high_roi"]
    assert meta["views"][1] == {"name": "cam_high_roi", "camera": HIGH, "box": [0.3, 0.2, 0.7, 0.8]}
    src = meta["sources"][0]
    assert (src["codebase_version"], src["source"], src["fps"], src["takeover_key"]) == (
        "v2.1",
        "expert",
        30,
        None,
    )
    assert set(store.episodes["task"]) == {"Pick up the yellow bottle on the table."}
    assert "RANDOM-INITIALISED" in store.provenance() and any(
        "RANDOM-INITIALISED" in x for x in report.lines
    )


def test_v30_datasets_into_one_store_with_source_tags(v30, tmp_path):
    rollouts, demos = v30
    specs = [DatasetSpec.parse(f"{demos}=expert"), DatasetSpec.parse(f"{rollouts}=rollout")]
    extract(str(tmp_path / "store"), specs, TINY_VIEWS, encoder(TINY_VIEWS), OPTS)
    store = open_store(tmp_path / "store")
    data, eps = store.load(), store.episodes
    assert list(eps["source"]) == ["expert"] * 2 + ["rollout"] * 3
    assert list(eps["dataset"]) == [0, 0, 1, 1, 1] and list(eps["episode_index"]) == [0, 1, 0, 1, 2]
    assert list(eps["has_intervention"]) == [False] * 2 + [True] * 3
    assert [s["codebase_version"] for s in store.meta["sources"]] == ["v3.0", "v3.0"]
    assert store.meta["sources"][1]["takeover_key"] == "intervention"
    assert data["features"].shape == (store.n_rows, 3 * 32)
    for e in range(5):
        rows = slice(eps["first_row"][e], eps["first_row"][e] + eps["n_rows"][e])
        k = data["frame_index"][rows]
        assert eps["n_rows"][e] == stride_points(k / 10.0, 0.5)  # every 5th frame at 10 fps
        np.testing.assert_array_equal(k, 5 * np.arange(len(k)))
        np.testing.assert_allclose(data["timestamp"][rows], k / 10.0, atol=1e-6)
        ep = eps["episode_index"][e]
        np.testing.assert_array_equal(data["state"][rows], np.stack([tiny.state(ep, i) for i in k]))
        expected = [tiny.takeover(ep, i) and e >= 2 for i in k]
        np.testing.assert_array_equal(data["intervention"][rows], np.asarray(expected, np.uint8))


def test_each_episode_takes_the_source_its_dataset_records(v30, tmp_path):
    """A dataset tagged `rollout` whose annotations/episodes.csv (vf sim's table: episode,
    outcome, source, kind) says which episodes are expert demonstrations and which HIL: the
    store records each episode's own source, the summary counts them, and training sees the
    paper's three sampler groups (expert, rollout success, rollout failure), not two."""
    from vfjax.config import get_config
    from vfjax.data import GROUPS, build_train_data, describe_groups, load_corpus, store_annotations
    from vfjax.formats.annotations import AnnotationError
    from vfjax.formats.stages import get_task

    rollouts, _ = v30
    root = tmp_path / "mixed"
    shutil.copytree(rollouts, root)
    (root / "annotations").mkdir()
    (root / "annotations" / "episodes.csv").write_text(
        "episode,outcome,source,kind\n0,success,expert,expert\n1,success,hil,takeover\n"
        "2,failure,rollout,collapse\n"
    )
    (root / "annotations" / "intervals.csv").write_text(
        "episode,outcome,stages_done\n1,success,\n2,failure,1\n"
    )
    spec = [DatasetSpec.parse(f"{root}=rollout")]
    report = extract(str(tmp_path / "store"), spec, TINY_VIEWS, encoder(TINY_VIEWS), OPTS)
    store = open_store(tmp_path / "store")
    assert list(store.episodes["source"]) == ["expert", "hil", "rollout"]
    assert store.meta["sources"][0]["episode_sources"] == "annotations/episodes.csv"
    assert store.meta["sources"][0]["source"] == "rollout"  # the tag, for unlisted episodes
    assert "sources 1 expert, 1 rollout, 1 hil (from annotations/episodes.csv, else the tag)" in (
        "\n".join(report.lines)
    )
    cfg = get_config("tiny")
    task = get_task(cfg.data.task)
    anns, unknown = store_annotations(store, task)
    assert not unknown  # the expert episode's outcome: success, by its source
    corpus = load_corpus(store)
    data, _ = build_train_data(corpus, anns, cfg, task.n_stages)
    groups = {GROUPS[g] for g in np.unique(np.asarray(data.group))}
    assert groups == {"expert-success", "rollout-success", "rollout-fail"}
    assert describe_groups(corpus, anns).endswith(
        "expert-success 1, rollout-success 1, rollout-fail 1"
    )
    # --source-from tag: the tag for every episode, as before the dataset's record was read
    tagged = Options(progress=False, batch_size=8, source_from="tag")
    extract(str(tmp_path / "tagged"), spec, TINY_VIEWS, encoder(TINY_VIEWS), tagged)
    assert list(open_store(tmp_path / "tagged").episodes["source"]) == ["rollout"] * 3
    # a bad row is refused naming the file and line, before anything is written
    (root / "annotations" / "episodes.csv").write_text(
        "episode,outcome,source,kind\n0,success,demo,expert\n"
    )
    with pytest.raises(AnnotationError, match=r"episodes.csv:2: episode 0: source 'demo' is not"):
        extract(str(tmp_path / "bad"), spec, TINY_VIEWS, encoder(TINY_VIEWS), OPTS)
    assert not (tmp_path / "bad").exists()


def test_decoding_in_line_or_ahead_writes_the_same_store(v30, tmp_path):
    """`--decode-ahead 0` (in line) and the default 1 (the next episode in a thread)."""
    rollouts, demos = v30
    specs = [DatasetSpec.parse(f"{demos}=expert"), DatasetSpec.parse(f"{rollouts}=rollout")]
    enc = encoder(TINY_VIEWS)
    stores = {}
    for ahead in (0, 1, 3):
        opts = Options(progress=False, batch_size=8, prefetch=ahead)
        extract(str(tmp_path / f"s{ahead}"), specs, TINY_VIEWS, enc, opts)
        stores[ahead] = open_store(tmp_path / f"s{ahead}").load()
    for ahead in (1, 3):
        for name, array in stores[0].items():
            np.testing.assert_array_equal(stores[ahead][name], array, err_msg=name)
    with pytest.raises(ValueError, match="prefetch must be >= 0"):
        Options(prefetch=-1)


def test_v30_decoding_finds_each_episodes_own_frames(v30):
    """Episodes 1 and 2 start mid-file in v3.0's concatenated videos: the seek must land right."""
    ds = open_dataset(v30[0])
    tables = FrameTables(ds)
    for ref in ds.episodes:
        ts = tables.read(ref)["timestamp"]
        keep = np.array([0, 7, len(ts) - 1])
        got = decode_episode(ref.videos[WRIST], ts, keep, ds.fps, 1e-4).astype(float)
        for img, k in zip(got, keep, strict=True):
            errors = [
                np.abs(img - tiny.frame(ref.episode_index, j, 48, 64)).mean()
                for j in (k - 1, k, k + 1)
            ]
            assert np.argmin(errors) == 1 and errors[1] < 10, (ref.episode_index, k, errors)


@pytest.mark.parametrize("version", ["v2.0", "v2.1"])
def test_v2_mpeg4_at_another_frame_rate(tmp_path, version):
    root = tiny.write_v2(tmp_path / "ds", version=version, fps=15, lengths=(31, 40))
    views = ViewSet((View("top", HIGH),), source="t")
    extract(str(tmp_path / "store"), [DatasetSpec(root, "hil")], views, encoder(views), OPTS)
    store = open_store(tmp_path / "store")
    ts = store.read("timestamp")
    assert (
        list(store.episodes["n_rows"]) == [5, 6]
        and store.meta["sources"][0]["codebase_version"] == version
    )
    targets = np.concatenate([0.5 * np.arange(5), 0.5 * np.arange(6)])
    assert np.all(np.abs(ts - targets) <= 0.5 / 15 + 1e-6)  # the nearest frame to each stride point
    assert list(store.read("frame_index")[:3]) == [
        0,
        7,
        15,
    ]  # 0.5 s falls between 7 and 8: the earlier


# ------------------------------------------------------------------------------ bad input


def test_not_a_dataset(tmp_path, v30):
    (tmp_path / "empty").mkdir()
    cases = {
        tmp_path / "missing": "no such directory",
        tmp_path / "empty": "meta/info.json is missing",
    }
    broken = tmp_path / "broken"
    shutil.copytree(v30[0], broken)
    shutil.rmtree(broken / "meta" / "episodes")
    cases[broken] = "not a complete v3.0 dataset: meta/episodes is missing"
    old = tiny.write_v2(tmp_path / "old", version="v1.6")
    cases[old] = "codebase_version 'v1.6' is not one of v2.0, v2.1, v3.0"
    for root, message in cases.items():
        with pytest.raises(DatasetError, match=message) as err:
            extract(
                str(tmp_path / "store"), [DatasetSpec(root)], TINY_VIEWS, encoder(TINY_VIEWS), OPTS
            )
        assert f"dataset {root}" in str(err.value)
    assert not (broken / "meta" / "episodes").exists()  # read in place, never repaired or fetched
    assert not (tmp_path / "store").exists()


def test_missing_camera_names_dataset_and_camera(tmp_path, v30):
    views = ViewSet((View("right", "observation.images.cam_right_wrist"),), source="t")
    with pytest.raises(
        DatasetError, match=r"camera observation.images.cam_right_wrist: the views use camera"
    ) as err:
        extract(str(tmp_path / "store"), [DatasetSpec(v30[0])], views, encoder(views), OPTS)
    assert f"dataset {v30[0]}" in str(
        err.value
    ) and "cam_high, observation.images.cam_left_wrist" in str(err.value)


def test_datasets_of_different_robots_do_not_mix(shared_dir, tmp_path, v30):
    specs = [DatasetSpec(shared_dir / G1), DatasetSpec(v30[0])]
    views = ViewSet((View("top", HIGH),), source="t")
    with pytest.raises(DatasetError, match=r"observation.state has 4 dims, but .* has 26"):
        extract(str(tmp_path / "store"), specs, views, encoder(views), OPTS)


def test_stride_shorter_than_a_frame(tmp_path, v30):
    with pytest.raises(
        DatasetError, match=r"stride 0.05 s is shorter than a frame \(0.1000 s at 10 fps\)"
    ):
        extract(
            str(tmp_path / "store"),
            [DatasetSpec(v30[0])],
            TINY_VIEWS,
            encoder(TINY_VIEWS),
            Options(stride_s=0.05),
        )


def test_missing_video_file_is_an_error_or_a_skipped_episode(tmp_path):
    root = tiny.write_v2(tmp_path / "ds", lengths=(20, 25, 30))
    (root / "videos/chunk-000" / HIGH / "episode_000001.mp4").unlink()
    views = ViewSet((View("top", HIGH),), source="t")
    url = str(tmp_path / "store")
    with pytest.raises(
        EpisodeError, match=f"episode 1, camera {HIGH}: video file .*episode_000001.mp4 is missing"
    ):
        extract(url, [DatasetSpec(root)], views, encoder(views), OPTS)
    report = extract(
        url,
        [DatasetSpec(root)],
        views,
        encoder(views),
        Options(progress=False, skip_bad_episodes=True),
    )
    store = open_store(url)
    assert list(store.episodes["episode_index"]) == [0, 2] and list(
        store.read("episode")[[0, -1]]
    ) == [0, 1]
    (skipped,) = store.meta["skipped"]
    assert (skipped["episode_index"], skipped["camera"]) == (1, HIGH) and "is missing" in skipped[
        "reason"
    ]
    assert any("skipped 1 episodes" in x for x in report.lines)
    assert any(f"episode 1, camera {HIGH}: video file" in x for x in report.lines)


@pytest.mark.parametrize(
    "bad, message",
    [
        (dict(video_frames={1: 22}), "the video has 22 frames, the parquet has 25"),
        (dict(video_frames={1: 27}), "the video has more frames than the parquet's 25"),
        (dict(video_fps={1: 12}), r"frame 1 is at 0.0833 s in the video, 0.1000 s in the parquet"),
    ],
)
def test_video_disagreeing_with_the_parquet_stops_then_resumes_skipping(tmp_path, bad, message):
    root = tiny.write_v2(tmp_path / "ds", lengths=(20, 25, 30), **bad)
    views = ViewSet((View("top", HIGH),), source="t")
    url = str(tmp_path / "store")
    with pytest.raises(EpisodeError, match=f"dataset {root}, episode 1, camera {HIGH}: {message}"):
        extract(url, [DatasetSpec(root)], views, encoder(views), OPTS)
    with pytest.raises(IncompleteStoreError):  # episode 0 is kept, the store is not complete
        open_store(url)
    report = extract(
        url,
        [DatasetSpec(root)],
        views,
        encoder(views),
        Options(progress=False, skip_bad_episodes=True),
    )
    assert report.resumed == 1  # episode 0 was not encoded again
    store = open_store(url)
    assert list(store.episodes["episode_index"]) == [0, 2]
    assert store.meta["skipped"][0]["episode_index"] == 1


def test_episode_without_a_video_of_a_camera(tmp_path, v30):
    """A v3.0 episode whose metadata lists no video for a camera: an episode error."""
    root = tmp_path / "ds"
    shutil.copytree(v30[0], root)
    path = root / "meta/episodes/chunk-000/file-000.parquet"
    table = pq.read_table(path)
    column = f"videos/{WRIST}/chunk_index"
    values = table[column].to_pylist()
    values[2] = None
    table = table.set_column(
        table.schema.get_field_index(column), column, pa.array(values, table[column].type)
    )
    pq.write_table(table, path)
    with pytest.raises(
        EpisodeError, match=f"episode 2, camera {WRIST}: the episode metadata has no video"
    ):
        extract(str(tmp_path / "store"), [DatasetSpec(root)], TINY_VIEWS, encoder(TINY_VIEWS), OPTS)
    opts = Options(progress=False, skip_bad_episodes=True)
    extract(str(tmp_path / "store"), [DatasetSpec(root)], TINY_VIEWS, encoder(TINY_VIEWS), opts)
    assert list(open_store(tmp_path / "store").episodes["episode_index"]) == [0, 1]
