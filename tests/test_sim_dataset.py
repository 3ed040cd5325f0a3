"""`vf sim` end to end: a tiny simulated dataset, read back with lerobot and vfjax.formats.

One dataset per task is generated once per session (five episodes, one of each kind but the
clean rollout, 64x80 px cameras, 2 frames/s: the paper's stride of 0.5 s); every test reads it.
The clean rollout is what each perturbed episode's counterfactual simulates (physics only), and
tests/test_sim_scene.py runs it; the expert kind is the clean success written. The long form
(`make test-long`) reads six episodes, one of each kind, at the default 10 frames/s as well.
Physics, rendering and lerobot's writer are the real ones; physics and control run at 50 Hz
whatever the frame rate.
"""

import csv
import json
import os
from pathlib import Path

import numpy as np
import pytest

import features.sim  # noqa: F401  (before mujoco: it chooses headless GL)

pytest.importorskip("mujoco")
pytest.importorskip("lerobot")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("SVT_LOG", "1")

import pyarrow.parquet as pq
from typer.testing import CliRunner

from features.sim import generate
from vfjax.formats import annotations as A
from vfjax.formats.lerobot import read_lerobot_episodes
from vfjax.formats.stages import get_task

ONE_OF_EACH = "expert=1,clean=1,retry=1,collapse=1,stuck=1,takeover=1"
BUT_CLEAN = "expert=1,retry=1,collapse=1,stuck=1,takeover=1"
HW = (64, 80)
FPS = 2  # the short form's frame rate; the long form's, the default 10 as well


def _make(
    root: Path,
    task: str,
    n: int = 6,
    mix: str = ONE_OF_EACH,
    seed: int = 0,
    workers: int = 2,
    fps: int = FPS,
) -> Path:
    out = root / f"{task}-{seed}-{n}-{fps}fps-{workers}w"
    generate.generate(
        task, out, n, seed=seed, mix=generate.parse_mix(mix), fps=fps, camera_hw=HW,
        workers=workers,
    )  # fmt: skip
    return out


@pytest.fixture(
    scope="session",
    params=[
        ("transfer-cube", FPS, BUT_CLEAN),
        ("insertion", FPS, BUT_CLEAN),
        pytest.param(("transfer-cube", 10, ONE_OF_EACH), marks=pytest.mark.long),
        pytest.param(("insertion", 10, ONE_OF_EACH), marks=pytest.mark.long),
    ],
    ids=["transfer-cube", "insertion", "transfer-cube-10fps", "insertion-10fps"],
)
def dataset(request, tmp_path_factory) -> tuple[str, Path]:
    task, fps, mix = request.param
    n = len(generate.parse_mix(mix))
    return task, _make(tmp_path_factory.mktemp("sim"), task, n, mix, fps=fps)


# Two slow-takeover episodes of the cube (seed 7 draws one of each of its causes), written by one
# process: read by the slow-takeover test, compared with two workers' by the same-seed test.
SLOW = ("transfer-cube", 2, "slow-takeover=1", 7)


@pytest.fixture(scope="module")
def slow_takeovers(tmp_path_factory) -> Path:
    return _make(tmp_path_factory.mktemp("slow"), *SLOW, workers=1)


def _sim(root: Path) -> dict:
    return json.loads((root / "annotations" / "sim.json").read_text())


def _frames(root: Path):
    """Per episode, the parquet columns as numpy arrays."""
    table = pq.read_table(sorted((root / "data").rglob("*.parquet")))
    cols = {c: np.asarray(table[c].to_pylist()) for c in table.column_names}
    return {
        int(e): {c: v[cols["episode_index"] == e] for c, v in cols.items()}
        for e in np.unique(cols["episode_index"])
    }


def _annotations(root: Path, task: str):
    sim = _sim(root)
    infos = read_lerobot_episodes(root)
    with (root / "annotations" / "episodes.csv").open() as f:
        rows = {int(r["episode"]): r for r in csv.DictReader(f)}
    infos = {
        e: A.EpisodeInfo(e, i.duration_s, rows[e]["outcome"], rows[e]["source"])
        for e, i in infos.items()
    }
    return sim, rows, infos, A.read_annotations(root / "annotations", infos, get_task(task))


def test_opens_with_lerobot_from_its_local_root_offline(dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    task, root = dataset
    ds = LeRobotDataset(f"vfjax/sim-{task}", root=root)
    fps = _sim(root)["fps"]
    assert ds.meta.info["codebase_version"] == "v3.0" and ds.fps == fps in (FPS, 10)
    assert ds.num_episodes == _sim(root)["episodes_requested"] and ds.meta.robot_type == "aloha"
    assert set(ds.meta.video_keys) == {
        "observation.images.cam_high",
        "observation.images.cam_left_wrist",
        "observation.images.cam_right_wrist",
    }
    item = ds[len(ds) // 2]
    assert item["observation.images.cam_high"].shape == (3, *HW)
    assert item["observation.state"].shape == (14,) and item["action"].shape == (14,)
    assert {"next.reward", "next.success", "intervention"} <= set(item)
    assert item["task"] == generate.scene.get_task(task).task_string
    # the cameras see something: the scene, not a blank frame
    assert float(item["observation.images.cam_high"].std()) > 0.02


def test_vfjax_reads_the_episodes_and_frames_lerobot_reads(dataset):
    import tiny_lerobot as tiny

    from vfjax.formats.lerobot import open_dataset, read_frame_table

    _, root = dataset
    assert tiny.vfjax_episodes(root) == tiny.lerobot_episodes(root)
    frames, parquet = read_frame_table(root), _frames(root)
    assert frames["takeover_key"] == "intervention" and frames["fps"] == float(_sim(root)["fps"])
    for e, f in parquet.items():
        mine = frames["episode_index"] == e
        np.testing.assert_array_equal(frames["index"][mine], f["index"])
        np.testing.assert_array_equal(frames["takeover"][mine], f["intervention"].reshape(-1))
    ds = open_dataset(root)
    assert [e.length for e in ds.episodes] == [len(parquet[e]["index"]) for e in sorted(parquet)]


def test_every_episode_is_long_enough_for_the_causal_window(dataset):
    _, root = dataset
    for r in _sim(root)["episodes"]:
        assert r["duration_s"] >= 20.0, r  # >= 40 samples at the paper's stride of 0.5 s


def test_stage_rewards_never_decrease_on_clean_successes(dataset):
    _, root = dataset
    frames = _frames(root)
    clean = [r for r in _sim(root)["episodes"] if r["outcome"] == "success" and not r["intervals"]]
    assert "expert" in {r["kind"] for r in clean}  # and the clean kind, where there is one
    for r in clean:
        reward = frames[r["episode"]]["next.reward"]
        assert np.all(np.diff(reward) >= 0) and reward[-1] == 4, r["episode"]
        success = frames[r["episode"]]["next.success"]
        np.testing.assert_array_equal(success, reward == 4)


def test_failures_have_a_row_at_or_before_the_reward_increase_they_failed_to_make(dataset):
    """The rule: a failed episode that completed s stages has its failure time no later than the
    moment the same episode without its perturbations (same seed, objects and timing) completes
    stage s + 1. That clean counterfactual is simulated with the episode, stage times in sim.json."""
    task, root = dataset
    sim, _, _, got = _annotations(root, task)
    failed = [r for r in sim["episodes"] if r["outcome"] == "failure"]
    assert {r["kind"] for r in failed} >= {"collapse", "stuck"}
    with (root / "annotations" / "failures.csv").open() as f:
        rows = {int(r["episode"]): r for r in csv.DictReader(f)}
    frames = _frames(root)
    for r in failed:
        e, s = r["episode"], r["stages_done"]
        assert float(rows[e]["t_fail"]) == r["t_fail"] and rows[e]["stages_done"] == ""
        # the matcher reads the sim's ground-truth stage back from the free-text reason
        assert got.episodes[e].stages_done == s == get_task(task).match(rows[e]["reason"])
        assert frames[e]["next.reward"].max() == s  # the recorded stage reward agrees
        nxt = r["clean_stage_times"][s] if r["clean_stage_times"] else None
        if nxt is not None:
            assert r["t_fail"] <= nxt, r
        # and it is not before the perturbation started acting
        first = min(m["start_s"] for m in r["mistakes"]) if r["mistakes"] else 0.0
        assert r["t_fail"] >= first


def test_retry_episodes_succeed_with_a_recovered_mistake_interval(dataset):
    task, root = dataset
    sim, _, _, got = _annotations(root, task)
    retries = [r for r in sim["episodes"] if r["kind"] == "retry"]
    assert retries
    for r in retries:
        a = got.episodes[r["episode"]]
        assert a.outcome == "success" and a.t_fail is None
        assert a.intervals and all(i.severity > 0 for i in a.intervals)
        (miss,) = [m for m in r["mistakes"] if m["cause"] == "miss"]
        assert (a.intervals[0].start_s, a.intervals[0].end_s) == (miss["start_s"], miss["end_s"])


def test_takeover_flags_form_the_annotated_segments(dataset):
    task, root = dataset
    sim, rows, infos, got = _annotations(root, task)
    frames = _frames(root)
    for r in sim["episodes"]:
        f = frames[r["episode"]]
        flag = f["intervention"].astype(bool)
        segs = A.takeover_segments(flag, f["timestamp"], infos[r["episode"]].duration_s)
        assert np.allclose(segs, r["takeovers"], atol=1e-5) and len(segs) == len(r["takeovers"])
        hil = rows[r["episode"]]["source"] == "hil"
        assert hil == (r["source"] == "hil") and (bool(segs) == hil), r["episode"]
        for t0, t1 in segs:  # each takeover ends the mistake interval it repaired
            ends = [i for i in got.episodes[r["episode"]].intervals if abs(i.end_s - t1) < 1e-5]
            assert len(ends) == 1 and ends[0].start_s <= t0 and ends[0].severity > 0


def test_episode_table_matches_the_annotations(dataset):
    task, root = dataset
    sim, rows, _, got = _annotations(root, task)
    n = sim["episodes_requested"]
    assert not got.unknown and set(got.episodes) == set(rows) == set(range(n))
    for e, row in rows.items():
        assert got.episodes[e].outcome == row["outcome"]
        assert (
            row["kind"] in generate.E.KINDS
            and row["source"] == generate.E.KINDS[row["kind"]].source
        )
    rep = sim["report"]
    assert rep["episodes"] == n and sum(v["episodes"] for v in rep["per_kind"].values()) == n
    assert {r["kind"] for r in rows.values()} == set(sim["mix"])  # one of each kind asked for


def test_slow_takeover_episodes_are_hil_successes_whose_mistake_develops_before_the_takeover(
    slow_takeovers,
):
    """A HIL set like the paper's: the mistake (a slow drift or hesitation, kinds no rollout kind
    has) starts developing seconds before the operator takes over; its interval, from that onset
    to the repair, is in sim.json and intervals.csv."""
    task, root = SLOW[0], slow_takeovers
    sim, rows, _, got = _annotations(root, task)
    causes = set()
    for r in sim["episodes"]:
        e = r["episode"]
        assert r["kind"] == "slow-takeover" and r["source"] == rows[e]["source"] == "hil"
        assert r["outcome"] == got.episodes[e].outcome == "success" and r["takeovers"], r
        (m,) = [m for m in r["mistakes"] if m["cause"] in ("slow-drift", "slow-stall")]
        causes.add(m["cause"])
        t0, t1 = r["takeovers"][0]
        assert m["start_s"] <= t0 - 1.5 and m["end_s"] == pytest.approx(t1), (m, t0)
        assert [m["start_s"], m["end_s"], 0.6] in r["intervals"]
        (i,) = got.episodes[e].intervals
        assert (i.start_s, i.end_s, i.severity) == pytest.approx((m["start_s"], t1, 0.6))
    assert causes == {"slow-drift", "slow-stall"}  # seed 7 draws one of each


def test_adding_kinds_leaves_the_existing_kinds_draws_alone():
    """Every existing dataset and seed stays the same: the plans (and what is left of each
    episode's random stream) of the kinds there were before slow-takeover, recorded then."""
    import hashlib

    E = generate.E
    h = hashlib.sha256()
    for task in ("transfer-cube", "insertion"):
        for kind in ("expert", "clean", "retry", "collapse", "stuck", "takeover"):
            for i in range(8):
                p, rng = E.make_plan(task, kind, 7, i), E.episode_rng(7, i)
                E.perturbations(task, kind, rng)
                state = (p.perturbations, p.style_seed, p.objects.round(9).tolist())
                h.update(repr((*state, int(rng.integers(2**31)))).encode())
    assert h.hexdigest() == "d75030c6856d2ec4d8c10cb8bda9d75a8899b617f38821cbd6062065abd74d9f"
    assert E.assign_kinds(7, {"retry": 1, "takeover": 2, "collapse": 1}, E.kinds_rng(3)) == [
        "collapse", "retry", "takeover", "retry", "takeover", "takeover", "collapse"
    ]  # fmt: skip
    assert "slow-takeover" not in E.DEFAULT_MIX


def _assert_same_dataset(a: Path, b: Path) -> None:
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files == sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    for rel in files:
        x, y = (a / rel).read_bytes(), (b / rel).read_bytes()
        if rel.suffix == ".mp4" and x != y:
            import av

            def decode(p):
                with av.open(str(p)) as c:
                    return [fr.to_ndarray(format="rgb24") for fr in c.decode(video=0)]

            assert all(
                np.array_equal(u, v) for u, v in zip(decode(a / rel), decode(b / rel), strict=True)
            )
        elif rel.name == "stats.json":
            assert json.loads(x) == json.loads(y)
        elif rel.name == "sim.json":
            sx, sy = json.loads(x), json.loads(y)
            for s in (sx, sy):
                for k in ("render_s", "render_fps", "total_s"):
                    s["report"].pop(k)
            assert sx == sy
        else:
            assert x == y, rel


def test_the_same_seed_gives_the_same_dataset_in_one_process_or_several(slow_takeovers, tmp_path):
    """Same, whether one process simulates every episode or two worker processes share them:
    identical parquet data, episode metadata, annotation tables and video frames;
    meta/stats.json equal as JSON (lerobot writes its keys in set order); sim.json equal but for
    the timings of its report. The two slow-takeover episodes (a takeover, its flags and the
    clean counterfactual each), one per worker, against the one process's that the slow-takeover
    test reads; the long form below writes three episodes of other kinds at 10 frames/s."""
    b = _make(tmp_path, *SLOW, workers=2)
    assert _sim(b)["episodes"][0]["takeovers"]  # the flags are compared, not only plain frames
    _assert_same_dataset(slow_takeovers, b)
    # and another seed draws other episodes
    x, y = (
        generate.E.make_plan("transfer-cube", "retry", 3, 0),
        generate.E.make_plan("transfer-cube", "retry", 4, 0),
    )
    assert not np.array_equal(x.objects, y.objects) and x.perturbations != y.perturbations


@pytest.mark.long
def test_the_same_seed_gives_the_same_dataset_in_one_process_or_several_long(tmp_path):
    """The same-seed test's full form: a retry, a takeover and a collapse (seed 3) at 10 frames/s,
    by one process and by two workers (one of them simulates two episodes in a row)."""
    mix = "retry=1,takeover=1,collapse=1"
    a = _make(tmp_path / "a", "transfer-cube", 3, mix, 3, workers=1, fps=10)
    b = _make(tmp_path / "b", "transfer-cube", 3, mix, 3, workers=2, fps=10)
    _assert_same_dataset(a, b)


def test_cli_writes_reports_and_refuses_to_overwrite(tmp_path):
    from vfjax.cli import app

    out = tmp_path / "ds"
    runner = CliRunner()
    # 2 frames/s: the report and the refusals are what is checked, not the frame rate's frames
    args = ["sim", "--task", "transfer-cube", "--episodes", "1", "--mix", "clean=1", "--out", str(out),
            "--height", "32", "--width", "40", "--fps", "2"]  # fmt: skip
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert "transfer-cube: 1 episodes" in res.output and "success rate 1/1" in res.output
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "--force" in res.output
    assert runner.invoke(app, [*args, "--force"]).exit_code == 0
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "x.txt").write_text("mine")
    args = ["sim", "--task", "transfer-cube", "--out", str(tmp_path / "notes"), "--force"]
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "not a LeRobot dataset" in res.output
    assert (tmp_path / "notes" / "x.txt").exists()


@pytest.mark.parametrize(
    ("extra", "problem"),
    [(["--fps", "7"], "--fps"), (["--task", "stack"], "--task"), (["--mix", "nope=1"], "bad mix")],
)
def test_cli_names_bad_arguments(tmp_path, extra, problem):
    from vfjax.cli import app

    args = ["sim", "--task", "insertion", "--out", str(tmp_path / "x"), *extra]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2 and problem in res.output
    assert not (tmp_path / "x").exists()
