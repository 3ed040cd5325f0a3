"""The feature store's format and completion protocol: the writer's journal, the reader's checks.

These tests write synthetic rows through `features.store_writer` (tensorstore and numpy only,
no torch) and read them back with `vfjax.formats.store`.
"""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tensorstore as ts

from features.store_writer import AlreadyComplete, ArrayDef, StoreWriter
from vfjax.formats import store as S

ARRAYS = {
    "features": ArrayDef("float16", 6, 4),
    "state": ArrayDef("float32", 2, 8),
    "episode": ArrayDef("int32", None, 8),
}
LENGTHS = (5, 3, 7)


def plan(**changes):
    return {
        "format": S.FORMAT,
        "format_version": S.FORMAT_VERSION,
        "stride_s": 0.5,
        "n_views": 2,
        "view_dim": 3,
        "views": [],
        "encoder": {
            "name": "test",
            "resolution": 32,
            "compute_dtype": "float32",
            "random_init": True,
            "seed": 0,
        },
        **changes,
    }


def rows(e, n):
    rng = np.random.default_rng(e)
    return {
        "features": rng.standard_normal((n, 6)).astype(np.float16),
        "state": rng.standard_normal((n, 2)).astype(np.float32),
        "episode": np.full(n, e, np.int32),
    }


def record(e, n):
    return {
        "dataset": 0,
        "episode_index": e,
        "source": "rollout",
        "n_frames": 15 * n,
        "fps": 30.0,
        "duration_s": n / 2,
        "task": "t",
        "outcome": None,
        "has_intervention": False,
    }


def write(url, episodes=None, skip=(), force=False, **plan_changes):
    w = StoreWriter(url, plan(**plan_changes), ARRAYS, sum(LENGTHS), force)
    for e in range(len(LENGTHS)) if episodes is None else episodes:
        if e < len(w.markers):
            continue
        if e in skip:
            w.skip_episode(
                e,
                {
                    "dataset": 0,
                    "root": "/d",
                    "episode_index": e,
                    "camera": "cam",
                    "reason": "bad video",
                },
            )
        else:
            w.write_episode(e, rows(w.next_episode, LENGTHS[e]), record(e, LENGTHS[e]))
    return w


def test_a_finished_store_reads_back(tmp_path):
    url = str(tmp_path / "store")
    write(url).finalize()
    store = S.open_store(url)
    assert store.n_rows == sum(LENGTHS) and store.n_episodes == 3
    assert list(store.episodes["first_row"]) == [0, 5, 8] and list(
        store.episodes["n_rows"]
    ) == list(LENGTHS)
    data = store.load()
    for e, n in enumerate(LENGTHS):
        first = store.episodes["first_row"][e]
        for name, value in rows(e, n).items():
            np.testing.assert_array_equal(data[name][first : first + n], value)
    np.testing.assert_array_equal(
        store.read("features", np.array([6, 0])), data["features"][[6, 0]]
    )
    assert store.provenance().startswith("test RANDOM-INITIALISED")
    assert not (tmp_path / "store" / "journal").exists()


def test_an_unfinished_store_is_never_read_as_whole_and_resumes(tmp_path):
    url = str(tmp_path / "store")
    write(url, episodes=[0, 1])
    with pytest.raises(S.IncompleteStoreError, match="unfinished extraction"):
        S.open_store(url)
    w = write(url)  # the same plan: resumes after the two finished episodes
    assert w.next_row == sum(LENGTHS)
    w.finalize()
    other = str(tmp_path / "whole")
    write(other).finalize()
    a, b = S.open_store(url).load(), S.open_store(other).load()
    for name in ARRAYS:
        np.testing.assert_array_equal(a[name], b[name])


def test_skipped_episodes_take_no_rows_and_are_listed(tmp_path):
    url = str(tmp_path / "store")
    meta = write(url, skip={1}).finalize()
    store = S.open_store(url)
    assert store.n_rows == 12 and list(store.episodes["episode_index"]) == [0, 2]
    assert list(store.read("episode")) == [0] * 5 + [1] * 7
    assert meta["skipped"] == [
        {"dataset": 0, "root": "/d", "episode_index": 1, "camera": "cam", "reason": "bad video"}
    ]


def test_writer_refuses_to_overwrite_or_mix_settings(tmp_path):
    url = str(tmp_path / "store")
    write(url, episodes=[0])
    with pytest.raises(
        S.StoreError, match=r"unfinished extraction with other settings \(stride_s\)"
    ):
        write(url, stride_s=1.0)
    write(url, stride_s=1.0, force=True).finalize()
    assert S.open_store(url).stride_s == 1.0
    with pytest.raises(AlreadyComplete):
        write(url, stride_s=1.0)
    with pytest.raises(S.StoreError, match="complete feature store made with other settings"):
        write(url)
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("mine")
    with pytest.raises(S.StoreError, match="not empty and is not a feature store"):
        write(str(tmp_path / "notes"), force=True)
    assert (tmp_path / "notes" / "todo.txt").read_text() == "mine"


def test_reader_checks_format_version_and_shapes(tmp_path):
    url = str(tmp_path / "store")
    write(url).finalize()
    meta_path = tmp_path / "store" / S.META_KEY
    meta = json.loads(meta_path.read_text())
    meta_path.write_text(json.dumps({**meta, "format_version": 99}))
    with pytest.raises(S.StoreError, match="format version 99; this vfjax reads version 1"):
        S.open_store(url)
    meta["arrays"]["state"]["shape"] = [15, 3]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(S.StoreError, match=r"array 'state' is float32 \[15, 2\], the header says"):
        S.open_store(url)
    with pytest.raises(S.StoreError, match="not a feature store"):
        S.open_store(str(tmp_path / "nothing"))


def test_a_url_store_works_like_a_path(tmp_path):
    url = f"file://{tmp_path}/remote"
    write(url).finalize()
    assert S.open_store(url).n_rows == sum(LENGTHS)
    assert S.kvstore_spec("gs://bucket/runs/a").to_json() == {
        "driver": "gcs",
        "bucket": "bucket",
        "path": "runs/a/",
    }
    spec = S.array_spec("gs://bucket/runs/a", "features")
    assert spec["kvstore"]["path"] == "runs/a/features/"


def test_killed_mid_episode_rows_are_rewritten(tmp_path):
    """Rows written past the last marker (a run killed mid-episode) are overwritten on resume."""
    url = str(tmp_path / "store")
    w = write(url, episodes=[0])
    garbage = ts.open(S.array_spec(url, "features"), open=True).result()
    garbage[5:8].write(np.full((3, 6), 9, np.float16)).result()  # half of episode 1, unmarked
    write(url).finalize()
    assert w.next_row == 5
    np.testing.assert_array_equal(
        S.open_store(url).read("features", slice(5, 8)), rows(1, 3)["features"]
    )


def test_the_reader_imports_neither_torch_nor_jax():
    code = "import sys, vfjax.formats.store; print(sorted(m for m in ('torch', 'jax', 'transformers', 'lerobot') if m in sys.modules))"
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    assert out.stdout.strip() == "[]"


def _chunk_files(url, name):
    return sorted(p for p in (Path(url) / name / "c").rglob("*") if p.is_file())


def test_a_chunk_deleted_or_cut_off_from_outside_is_refused_never_read_as_zeros(tmp_path):
    """TensorStore stores no chunk equal to the fill value and reads an absent one as zeros:
    the writer stores every chunk (a zero one included) and says so in the header, so a chunk
    lost after the store was written is refused by name."""
    url = str(tmp_path / "store")
    w = StoreWriter(url, plan(), ARRAYS, sum(LENGTHS), False)
    for e, n in enumerate(LENGTHS):
        r = rows(e, n)
        r["state"][:] = 0  # whole chunks of zeros: stored all the same
        w.write_episode(e, r, record(e, n))
    w.finalize()
    assert S.open_store(url).meta[S.EVERY_CHUNK] is True
    n_chunks = -(-sum(LENGTHS) // 8)  # state's 8-row chunks
    assert len(_chunk_files(url, "state")) == n_chunks
    np.testing.assert_array_equal(S.open_store(url).read("state"), 0)

    _chunk_files(url, "state")[1].unlink()
    with pytest.raises(S.StoreError, match=r"array 'state' cannot be read whole \(.*missing"):
        S.open_store(url).load()
    with pytest.raises(S.StoreError, match="extract it again"):
        S.open_store(url).read("state", np.array([9]))

    cut = _chunk_files(url, "features")[0]
    cut.write_bytes(cut.read_bytes()[:10])
    with pytest.raises(S.StoreError, match=r"array 'features' cannot be read whole"):
        S.open_store(url).read("features")


def test_a_store_from_before_every_chunk_was_stored_reads_as_before(tmp_path):
    url = str(tmp_path / "store")
    write(url).finalize()
    meta_path = Path(url) / S.META_KEY
    meta = json.loads(meta_path.read_text())
    del meta[S.EVERY_CHUNK]
    meta_path.write_text(json.dumps(meta))
    assert S.open_store(url).load()["episode"].tolist() == [0] * 5 + [1] * 3 + [2] * 7
