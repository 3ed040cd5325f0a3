"""A corpus of corrupted LeRobot datasets, and what `vf extract` must say of each.

Every entry is a copy of one of two tiny datasets written by tests/tiny_lerobot.py, corrupted
one way: `v2.1` (hand-written layout: three episodes of 20, 25 and 30 frames at 10 fps, each its
own parquet and mp4) or `v3.0` (lerobot's own writer: three episodes of 20, 30 and 40 frames in
one data file and one video file). One camera, `observation.images.cam_high`, 16 x 16 px.

`outcome` is what the user sees (tests/test_bad_datasets.py runs each through `vf extract`):

- `dataset`: the run is refused, before anything is written: a problem of the whole dataset.
- `episode`: the run is refused naming the episode; with `--skip-bad-episodes` the episode is
  skipped and the store lists it with its reason.
- `all-episodes`: every episode has the problem, so the run is refused even with
  `--skip-bad-episodes`.
- `read`: harmless, read as lerobot reads it; the store holds every episode.

The message (first line of stderr, `error: `) names the dataset, the episode where one applies,
the file (`file`, relative to the dataset, where one applies) and contains `problem`.

    python tests/bad_datasets.py OUT    # write the whole corpus under OUT, and list it
"""

from __future__ import annotations

import json
import math
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import tiny_lerobot as tiny  # tests/ is on the path: pytest's, or this script's own folder

CAMERA = "observation.images.cam_high"
SIZE = (16, 16)
V21_LENGTHS = (20, 25, 30)
V30_LENGTHS = (20, 30, 40)
V21_DATA = "data/chunk-000/episode_{:06d}.parquet"
V21_VIDEO = f"videos/chunk-000/{CAMERA}/episode_{{:06d}}.mp4"
V30_DATA = "data/chunk-000/file-000.parquet"
V30_VIDEO = f"videos/{CAMERA}/chunk-000/file-000.mp4"
V30_EPISODES = "meta/episodes/chunk-000/file-000.parquet"
INFO = "meta/info.json"


@dataclass(frozen=True)
class Bad:
    name: str
    base: str  # "v2.1" or "v3.0": the tiny dataset copied and corrupted
    corrupt: Callable[[Path], None]
    outcome: str  # dataset, episode, all-episodes or read (module docstring)
    problem: str = ""  # a phrase of the message
    file: str | None = None  # the file the message names, relative to the dataset
    episode: int | None = None  # the episode the message names
    camera: bool = False  # the message names the camera
    beside: bool = False  # given after a good dataset (another robot mixed in)
    decoded: bool = False  # found only while decoding, after earlier episodes were written
    doc: str = ""  # the corruption, in words (docs/reliability.md)

    @property
    def kept(self) -> list[int]:
        """The episodes a store holds after --skip-bad-episodes (or of a `read` dataset)."""
        n = len(V21_LENGTHS if self.base == "v2.1" else V30_LENGTHS)
        return [e for e in range(n) if e != self.episode]


# ---------------------------------------------------------------- corruption helpers


def _info(root: Path, edit: Callable[[dict], None]) -> None:
    info = json.loads((root / INFO).read_text())
    edit(info)
    (root / INFO).write_text(json.dumps(info, indent=4))


def _truncate(path: Path, fraction: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])


def _table(path: Path, edit: Callable[[pa.Table], pa.Table]) -> None:
    pq.write_table(edit(pq.read_table(path)), path)


def _set(table: pa.Table, name: str, values: pa.Array) -> pa.Table:
    i = table.schema.get_field_index(name)
    return table.set_column(i, name, values) if i >= 0 else table.append_column(name, values)


def _state(table: pa.Table, values, type_: pa.DataType) -> pa.Table:
    return _set(table, "observation.state", pa.array(values, type_))


def _episode_column(root: Path, name: str, edit: Callable[[list], None]) -> None:
    def change(table: pa.Table) -> pa.Table:
        values = table[name].to_pylist()
        edit(values)
        return _set(table, name, pa.array(values, table[name].type))

    _table(root / V30_EPISODES, change)


def _nan_state(root: Path) -> None:
    def edit(table: pa.Table) -> pa.Table:
        state = [list(s) for s in table["observation.state"].to_pylist()]
        state[7][2] = math.nan
        return _state(table, state, table["observation.state"].type)

    _table(root / V21_DATA.format(1), edit)


def _state_width(root: Path, width: int, episodes) -> None:
    for e in episodes:
        n = V21_LENGTHS[e]
        state = [np.resize(tiny.state(e, k), width) for k in range(n)]
        _table(
            root / V21_DATA.format(e),
            lambda t, s=state: _state(t, s, pa.list_(pa.float32(), width)),
        )


def _other_robot_state(root: Path) -> None:
    _state_width(root, 6, range(len(V21_LENGTHS)))
    _info(root, lambda info: info["features"]["observation.state"].update(shape=[6]))


def _other_robot_cameras(root: Path) -> None:
    other = "observation.images.cam_front"
    _info(root, lambda info: info["features"].update({other: info["features"].pop(CAMERA)}))
    (root / "videos/chunk-000" / CAMERA).rename(root / "videos/chunk-000" / other)


def _declared_not_written(root: Path) -> None:
    """info.json declares next.reward; episodes 0 and 2 have it, episode 1 does not."""
    feature = {"dtype": "float32", "shape": [1], "names": None}
    _info(root, lambda info: info["features"].update({"next.reward": feature}))
    for e in (0, 2):
        n = V21_LENGTHS[e]
        _table(
            root / V21_DATA.format(e), lambda t, n=n: _set(t, "next.reward", pa.array([0.0] * n))
        )


def _short_video(root: Path) -> None:
    """Episode 1's mp4 re-encoded with its first 15 frames (the parquet has 25)."""
    h, w = SIZE
    frames = [tiny.frame(1, k, h, w) for k in range(15)]
    tiny._write_mp4(root / V21_VIDEO.format(1), frames, 10, "mpeg4")


def _reversed_jsonl(root: Path) -> None:
    path = root / "meta/episodes.jsonl"
    lines = path.read_text().splitlines()
    path.write_text("\n".join(reversed(lines)) + "\n")


def _cut_video_at_episode_2(root: Path) -> None:
    """The v3.0 video file cut where episode 2's frames begin (its index, at the front, kept)."""
    import av

    path = root / V30_VIDEO
    start = sum(V30_LENGTHS[:2]) / 10
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        pos = next(
            p.pos
            for p in container.demux(stream)
            if p.pts is not None and p.pts * stream.time_base >= start - 1e-6
        )
    path.write_bytes(path.read_bytes()[:pos])


def _swap_episode_rows(root: Path) -> None:
    _table(root / V30_EPISODES, lambda t: t.take([0, 2, 1]))


def _shift_index(values: list) -> None:
    values[1] += 5


def _past_the_end(root: Path) -> None:
    _episode_column(root, f"videos/{CAMERA}/from_timestamp", lambda v: v.__setitem__(2, 100.0))
    _episode_column(root, f"videos/{CAMERA}/to_timestamp", lambda v: v.__setitem__(2, 104.0))


# ---------------------------------------------------------------- the corpus

CORPUS: tuple[Bad, ...] = (
    # info.json that disagrees with itself or the episode metadata: the whole dataset
    Bad(
        "info-total-episodes",
        "v2.1",
        lambda r: _info(r, lambda i: i.update(total_episodes=5)),
        "dataset",
        "meta/info.json says 5 episodes but the episode metadata lists 3",
        INFO,
        doc="info.json's total_episodes is 5, the episode metadata lists 3",
    ),
    Bad(
        "info-fps-missing",
        "v2.1",
        lambda r: _info(r, lambda i: i.pop("fps")),
        "dataset",
        "meta/info.json has no positive fps (got None)",
        INFO,
        doc="info.json has no fps",
    ),
    Bad(
        "info-fps-zero",
        "v3.0",
        lambda r: _info(r, lambda i: i.update(fps=0)),
        "dataset",
        "meta/info.json has no positive fps (got 0)",
        INFO,
        doc="info.json's fps is 0",
    ),
    Bad(
        "info-state-no-shape",
        "v2.1",
        lambda r: _info(r, lambda i: i["features"]["observation.state"].pop("shape")),
        "dataset",
        "observation.state has no shape",
        INFO,
        doc="info.json's observation.state has no shape",
    ),
    Bad(
        "info-state-width",
        "v2.1",
        lambda r: _info(r, lambda i: i["features"]["observation.state"].update(shape=[6])),
        "all-episodes",
        "observation.state in data/chunk-000/episode_000000.parquet has 4 values per frame, "
        "meta/info.json says 6",
        V21_DATA.format(0),
        episode=0,
        doc="info.json says observation.state has 6 values, every parquet has 4",
    ),
    Bad(
        "info-declares-a-missing-column",
        "v2.1",
        _declared_not_written,
        "episode",
        "lacks column(s) next.reward, which meta/info.json declares",
        V21_DATA.format(1),
        episode=1,
        doc="info.json declares next.reward; episode 1's parquet lacks it",
    ),
    # the frame tables
    Bad(
        "truncated-parquet",
        "v2.1",
        lambda r: _truncate(r / V21_DATA.format(1)),
        "episode",
        "cannot read data/chunk-000/episode_000001.parquet",
        V21_DATA.format(1),
        episode=1,
        doc="episode 1's parquet cut to half its bytes",
    ),
    Bad(
        "v30-truncated-parquet",
        "v3.0",
        lambda r: _truncate(r / V30_DATA),
        "all-episodes",
        "cannot read data/chunk-000/file-000.parquet",
        V30_DATA,
        episode=0,
        doc="the one data file of a v3.0 dataset cut to half its bytes",
    ),
    Bad(
        "missing-column",
        "v2.1",
        lambda r: _table(r / V21_DATA.format(1), lambda t: t.drop_columns(["timestamp"])),
        "episode",
        "lacks column(s) timestamp",
        V21_DATA.format(1),
        episode=1,
        doc="episode 1's parquet has no timestamp column",
    ),
    Bad(
        "extra-column",
        "v2.1",
        lambda r: _table(
            r / V21_DATA.format(1), lambda t: _set(t, "junk", pa.array(["x"] * len(t)))
        ),
        "read",
        doc="episode 1's parquet has a column info.json does not declare (not read)",
    ),
    Bad(
        "state-strings",
        "v2.1",
        lambda r: _table(
            r / V21_DATA.format(1),
            lambda t: _state(
                t,
                [[str(x) for x in s] for s in t["observation.state"].to_pylist()],
                pa.list_(pa.string()),
            ),
        ),
        "episode",
        "observation.state in data/chunk-000/episode_000001.parquet holds list<",
        V21_DATA.format(1),
        episode=1,
        doc="episode 1's observation.state stored as strings",
    ),
    Bad(
        "timestamp-strings",
        "v2.1",
        lambda r: _table(
            r / V21_DATA.format(1),
            lambda t: _set(t, "timestamp", pa.array([str(x) for x in t["timestamp"].to_pylist()])),
        ),
        "episode",
        "timestamp in data/chunk-000/episode_000001.parquet holds string, not numbers",
        V21_DATA.format(1),
        episode=1,
        doc="episode 1's timestamps stored as strings",
    ),
    Bad(
        "state-width",
        "v2.1",
        lambda r: _state_width(r, 3, [1]),
        "episode",
        "has 3 values per frame, meta/info.json says 4",
        V21_DATA.format(1),
        episode=1,
        doc="episode 1's observation.state has 3 values a frame, info.json says 4",
    ),
    Bad(
        "state-nan",
        "v2.1",
        _nan_state,
        "episode",
        "observation.state is NaN or infinite at frame 7",
        V21_DATA.format(1),
        episode=1,
        doc="a NaN in episode 1's observation.state at frame 7",
    ),
    Bad(
        "frames-out-of-order",
        "v2.1",
        lambda r: _table(r / V21_DATA.format(1), lambda t: t.take(np.arange(len(t))[::-1])),
        "episode",
        "frame_index is not 0, 1, ..., n-1 in the row order of",
        V21_DATA.format(1),
        episode=1,
        doc="episode 1's parquet rows in reverse order",
    ),
    Bad(
        "episodes-out-of-order",
        "v2.1",
        _reversed_jsonl,
        "read",
        doc="episodes.jsonl lists the episodes in reverse (sorted, as lerobot's loader does)",
    ),
    # the videos
    Bad(
        "truncated-video",
        "v2.1",
        lambda r: _truncate(r / V21_VIDEO.format(1)),
        "episode",
        "no video stream can be read from it",
        V21_VIDEO.format(1),
        episode=1,
        camera=True,
        doc="episode 1's mp4 cut to half its bytes (its index is lost)",
    ),
    Bad(
        "short-video",
        "v2.1",
        _short_video,
        "episode",
        "the video has 15 frames, the parquet has 25",
        V21_VIDEO.format(1),
        episode=1,
        camera=True,
        decoded=True,
        doc="episode 1's mp4 holds 15 frames, its parquet 25",
    ),
    Bad(
        "v30-truncated-video",
        "v3.0",
        _cut_video_at_episode_2,
        "episode",
        "the video has 0 frames, the parquet has 40",
        V30_VIDEO,
        episode=2,
        camera=True,
        decoded=True,
        doc="the one video file of a v3.0 dataset cut where episode 2 begins",
    ),
    # v3.0's episode table against its files
    Bad(
        "v30-episodes-out-of-order",
        "v3.0",
        _swap_episode_rows,
        "dataset",
        "row 1 is episode 2, but lerobot reads row 1 of the episode table as episode 1",
        V30_EPISODES,
        episode=2,
        doc="the v3.0 episode table's rows 1 and 2 swapped",
    ),
    Bad(
        "v30-truncated-episode-table",
        "v3.0",
        lambda r: _truncate(r / V30_EPISODES),
        "dataset",
        f"cannot read {V30_EPISODES}",
        V30_EPISODES,
        doc="the v3.0 episode table cut to half its bytes",
    ),
    Bad(
        "v30-index-range",
        "v3.0",
        lambda r: (
            _episode_column(r, "dataset_from_index", _shift_index),
            _episode_column(r, "dataset_to_index", _shift_index),
        ),
        "episode",
        "holds this episode's frames at index 20 to 49, but the episode table says "
        "dataset_from_index 25, dataset_to_index 55",
        V30_DATA,
        episode=1,
        doc="episode 1's dataset_from_index / dataset_to_index 5 frames off its rows",
    ),
    Bad(
        "v30-video-past-the-end",
        "v3.0",
        _past_the_end,
        "episode",
        "puts this episode at 100.000 s to 104.000 s (videos/observation.images.cam_high/"
        "from_timestamp, to_timestamp)",
        V30_VIDEO,
        episode=2,
        camera=True,
        doc="episode 2's from_timestamp / to_timestamp at 100 s / 104 s of a 9 s video",
    ),
    Bad(
        "v30-from-timestamp",
        "v3.0",
        lambda r: _episode_column(
            r, f"videos/{CAMERA}/from_timestamp", lambda v: v.__setitem__(1, 3.0)
        ),
        "episode",
        "the video has 20 frames, the parquet has 30",
        V30_VIDEO,
        episode=1,
        camera=True,
        decoded=True,
        doc="episode 1's from_timestamp 1 s late (3 s instead of 2 s)",
    ),
    # another robot beside a good dataset
    Bad(
        "other-robot-state",
        "v2.1",
        _other_robot_state,
        "dataset",
        "observation.state has 6 dims, but",
        beside=True,
        doc="a second dataset whose observation.state has 6 values, the first's 4",
    ),
    Bad(
        "other-robot-cameras",
        "v2.1",
        _other_robot_cameras,
        "dataset",
        "the views use camera observation.images.cam_high, which the dataset does not have "
        "(its cameras: observation.images.cam_front)",
        camera=True,
        beside=True,
        doc="a second dataset with camera cam_front, not the views' cam_high",
    ),
)
BY_NAME = {b.name: b for b in CORPUS}
assert len(BY_NAME) == len(CORPUS)


def write_bases(out: Path) -> dict[str, Path]:
    """The two good datasets every entry copies: {"v2.1": root, "v3.0": root}."""
    return {
        "v2.1": tiny.write_v2(out / "good-v2.1", lengths=V21_LENGTHS, size=SIZE),
        "v3.0": tiny.write_v30(
            out / "good-v3.0", lengths=V30_LENGTHS, size=SIZE, cameras=("cam_high",)
        ),
    }


def build(out: Path, bases: dict[str, Path] | None = None) -> dict[str, Path]:
    """Every dataset of the corpus under `out` (and the good bases): {name: root}."""
    out.mkdir(parents=True, exist_ok=True)
    bases = bases or write_bases(out)
    roots = dict(bases)
    for bad in CORPUS:
        root = out / bad.name
        shutil.copytree(bases[bad.base], root)
        bad.corrupt(root)
        roots[bad.name] = root
    return roots


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: python tests/bad_datasets.py OUT")
    for name, root in build(Path(sys.argv[1])).items():
        bad = BY_NAME.get(name)
        print(f"{root}  {bad.outcome + ': ' + bad.doc if bad else 'the good dataset'}")
