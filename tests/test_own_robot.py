"""The job on a robot the project was not built on, as a new user runs it from the command line.

The shared G1 set (a Unitree humanoid: one camera, 26-dimensional state, 30 fps, AV1, LeRobot
v2.1, no annotations) with a task file the test writes. Its annotations are the test's own
fixture (written here, not a claim about what happened in those episodes): two failures with
reasons and a t_fail, a recovered mistake, successes, and episodes left unannotated. Fast tests
pin each error a user meets on that path as one line naming the file or flag, exit code 2.
"""

import csv
import json

import pyarrow.parquet as pq
import pytest
from conftest import vf_serve_process
from g1 import G1
from toy import run


def refused(res, *fragments):
    """A user's error: exit code 2, one `error:` line holding every fragment, no traceback."""
    assert res.exit_code == 2, res.output
    lines = [line for line in res.stderr.splitlines() if line.strip()]
    assert lines and lines[0].startswith("error: "), res.stderr
    for fragment in fragments:
        assert fragment in lines[0], res.stderr
    assert "Traceback" not in res.output


# --------------------------------------------------------------------- errors on the path


def test_a_missing_task_file_is_named_by_every_command(tmp_path):
    missing = tmp_path / "missing.toml"
    refused(run("train", tmp_path / "store", "--out", tmp_path / "r", "--task-file", missing),
            str(missing), "no such task file")  # fmt: skip
    refused(run("sweep", tmp_path / "store", "--out", tmp_path / "w", "--sweep", "seeds",
                "--task-file", missing), str(missing))  # fmt: skip
    refused(run("task", "check", missing), str(missing))
    (tmp_path / "bad.toml").write_text('name = "x"\nstages = "reach"\n')
    refused(run("task", "check", tmp_path / "bad.toml"), "stages must be a list")


def test_annotations_check_names_a_missing_dataset_and_wants_a_task(shared_dir, tmp_path):
    refused(run("annotations", "check", tmp_path / "nope", "--task", "sandwich"),
            f"dataset {tmp_path / 'nope'}: no such directory")  # fmt: skip
    ann = tmp_path / "ann"
    assert run("annotations", "init", shared_dir / G1, "--annotations", ann).exit_code == 0
    # No built-in vocabulary is assumed for a robot the project does not know.
    refused(run("annotations", "check", shared_dir / G1, "--annotations", ann),
            "no task: pass --task", "--task-file", "task.toml")  # fmt: skip
    refused(run("annotations", "check", shared_dir / G1, "--annotations", tmp_path / "none",
                "--task", "sandwich"), "no annotation directory", "vf annotations init")  # fmt: skip


@pytest.mark.parametrize(
    "assignment, message",
    [
        ("train.pos_weight_clip=0.1", "'0.1' is not 2 numbers"),
        ("train.seeed=1", "did you mean train.seed? (fields: lr, weight_decay"),
        ("labels.lead_s=9", "labels.ambiguous_s (5.0) must be >= labels.lead_s (9.0)"),
    ],
)
def test_set_overrides_say_what_is_wrong(assignment, message):
    refused(run("config", "show", "paper-live", "--set", assignment), "--set", message)


def test_views_and_annotations_start_from_the_dataset(shared_dir, tmp_path):
    from features.views import DEFAULT_ROI, load_views
    from vfjax.formats.annotations import read_annotations
    from vfjax.formats.lerobot import read_lerobot_episodes
    from vfjax.formats.stages import load_task

    res = run("views", "init", shared_dir / G1, "--out", tmp_path / "views.toml")
    assert res.exit_code == 0, res.output
    views = load_views(tmp_path / "views.toml")
    assert [(v.name, v.camera, v.box) for v in views.views] == [
        ("cam_high", "observation.images.cam_high", None),
        ("cam_high_roi", "observation.images.cam_high", DEFAULT_ROI),
    ]
    refused(run("views", "init", shared_dir / G1, "--out", tmp_path / "views.toml"), "--force")
    refused(run("views", "init", tmp_path, "--out", tmp_path / "v2.toml"), f"dataset {tmp_path}")

    res = run("task", "init", "--out", tmp_path / "task.toml", "--name", "pick-bottle",
              "--stages", "reach, grasp,lift")  # fmt: skip
    assert res.exit_code == 0, res.output
    task = load_task(tmp_path / "task.toml")
    assert (task.name, task.stages) == ("pick-bottle", ("reach", "grasp", "lift"))
    res = run("task", "check", tmp_path / "task.toml", "--reason", "dropped the bottle",
              "--reason", "missed the grasp")  # fmt: skip
    assert res.exit_code == 0 and "stages_done 2" in res.stdout and "stages_done 1" in res.stdout
    refused(run("task", "check", tmp_path / "task.toml", "--reason", "the robot stopped"),
            "1 of 1 reason(s) match no single stage")  # fmt: skip

    ann = tmp_path / "ann"
    res = run("annotations", "init", shared_dir / G1, "--annotations", ann)
    assert res.exit_code == 0 and "12 of unknown outcome" in res.stdout, res.output
    episodes = read_lerobot_episodes(shared_dir / G1)
    rows = list(csv.DictReader((ann / "intervals.csv").open()))
    assert [int(r["episode"]) for r in rows] == list(episodes)
    assert {r["outcome"] for r in rows} == {"unknown"}
    for r in rows:
        assert float(r["duration_s"]) == pytest.approx(
            episodes[int(r["episode"])].duration_s, abs=1e-3
        )
    # The template reads back as "nothing known yet", and is never overwritten.
    result = read_annotations(ann, episodes, task)
    assert result.episodes == {} and result.unknown == tuple(episodes)
    before = (ann / "intervals.csv").read_bytes()
    refused(run("annotations", "init", shared_dir / G1, "--annotations", ann), "not overwritten")
    assert (ann / "intervals.csv").read_bytes() == before
    # A table of another dataset is caught by its durations.
    text = (
        (ann / "intervals.csv")
        .read_text()
        .replace(f"0,unknown,{rows[0]['duration_s']}", "0,unknown,99.0")
    )
    (ann / "intervals.csv").write_text(text)
    refused(run("annotations", "check", shared_dir / G1, "--annotations", ann,
                "--task-file", tmp_path / "task.toml"),
            "intervals.csv:2: episode 0: duration_s 99.0 s does not match the episode's")  # fmt: skip


# -------------------------------------------------------------------- the whole path, slow


# The test's fixture annotations (see the module docstring) for the whole set and for the short
# form's cut of its first six episodes: the episode that failed with a t_fail and a mistake
# interval ("dropped the bottle"), the one that failed without ("missed the grasp"), the one
# that recovered a mistake, the plain successes; every other episode is left unknown.
FIXTURES = {
    12: {"dropped": 3, "missed": 7, "recovered": 5, "success": (0, 1, 2, 4, 6)},  # 8-11 unknown
    6: {"dropped": 3, "missed": 4, "recovered": 2, "success": (0, 1)},  # 5 unknown
}


def _annotate(ann, episodes, fx):
    """The fixture `fx` (of FIXTURES) over `vf annotations init`'s template."""
    rows = list(csv.DictReader((ann / "intervals.csv").open()))
    fixture = {
        fx["dropped"]: ("failure", "4.0", "6.5", "dropped the bottle"),
        fx["missed"]: ("failure", "", "", "missed the grasp"),
        fx["recovered"]: ("success", "1.0", "2.5", "regrasped the bottle"),
    }
    for r in rows:
        e = int(r["episode"])
        if e in fixture:
            r["outcome"], r["start_1"], r["end_1"], r["reason"] = fixture[e]
        elif e in fx["success"]:
            r["outcome"] = "success"
    with (ann / "intervals.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    t_fail = round(episodes[fx["dropped"]].duration_s - 3.0, 2)
    (ann / "failures.csv").write_text(
        f"episode,t_fail,stages_done,reason\n{fx['dropped']},{t_fail},,dropped the bottle\n"
    )


@pytest.mark.slow
@pytest.mark.parametrize(
    "n_episodes",
    [pytest.param(12, marks=pytest.mark.long, id="whole-set"), pytest.param(6, id="six-episodes")],
)
def test_the_whole_job_on_a_robot_of_its_own(shared_dir, tmp_path, vf_exe, n_episodes):
    """Every command of the job on the set (long form: all 12 episodes) or on its first six
    (the short form, with tests/test_exp_bf16_encoder.py's cut: the same files, the meta cut):
    the same commands, flags and fixture kinds; extraction, which costs per episode, at half."""
    from test_exp_bf16_encoder import _first_episodes

    from vfjax.formats.lerobot import read_lerobot_episodes

    fx = FIXTURES[n_episodes]
    data = shared_dir / G1
    if n_episodes < 12:
        data = _first_episodes(data, tmp_path / "g1", n_episodes)
    frames = json.loads((data / "meta" / "info.json").read_text())["total_frames"]
    assert n_episodes < 12 or frames == 4489
    ann, task = tmp_path / "annotations", tmp_path / "task.toml"
    ok = lambda res: res.exit_code == 0 or pytest.fail(res.output)  # noqa: E731

    ok(run("views", "init", data, "--out", tmp_path / "views.toml"))
    ok(run("task", "init", "--out", task, "--name", "pick-bottle", "--stages", "reach,grasp,lift"))
    ok(run("annotations", "init", data, "--annotations", ann))
    _annotate(ann, read_lerobot_episodes(data), fx)
    res = run("annotations", "check", data, "--annotations", ann, "--task-file", task)
    ok(res)
    assert "task 'pick-bottle' (3 stages)" in res.stdout
    n_success = len(fx["success"]) + 1  # and the recovered one
    assert f"outcome known: {n_success + 2} ({n_success} success, 2 failure)" in res.stdout
    assert "failures by stages done: 1: 1, 2: 1" in res.stdout

    store = tmp_path / "store"
    ok(run("extract", f"{data}=rollout", "--views", tmp_path / "views.toml", "--out", store,
           "--random-init", "--encoder-size", "vit-s16", "--resolution", "32",
           "--batch-size", "16"))  # fmt: skip

    small = ["--set", "train.max_epochs=3", "--set", "train.warmup_epochs=1",
             "--set", "model.d_model=32", "--set", "model.n_heads=2", "--set", "model.n_layers=1",
             "--set", "model.seq_len=8", "--set", "train.batch_size=32"]  # fmt: skip
    common = ["--annotations", ann, "--task-file", task, "--val-episode", "1",
              "--val-episode", "3"]  # fmt: skip
    run_dir = tmp_path / "run"
    res = run("train", store, "--out", run_dir, "--config", "paper-live", *common, *small)
    ok(res)
    assert "task 'pick-bottle': reach, grasp, lift" in res.stdout
    # paper-live's labels: the single point, and it says what of the data it leaves unused.
    assert (
        "supervision: V_mc mc-smooth; V_bin from the single-point t_fail (the mistake intervals "
        "of 2 episodes are not used: labels.vbin_route=intervals uses them); takeovers not used "
        "(the data flags none)"
    ) in res.stdout
    assets = json.loads((run_dir / "assets.json").read_text())
    assert assets["task_stages"]["stages"] == ["reach", "grasp", "lift"]
    assert sorted(assets["split"]["val"]) == [1, 3]

    sweep_file = tmp_path / "sweeps.py"
    sweep_file.write_text(
        "from vfjax.sweeps import Group, Sweep\n"
        "SWEEPS = {'two-seeds': Sweep(name='two-seeds', base='paper-live', description='two',\n"
        "          groups=(Group('seeds', members=({'seed': 0}, {'seed': 1})),))}\n"
    )
    sweep_dir = tmp_path / "sweep"
    ok(run("sweep", store, "--out", sweep_dir, "--sweep", "two-seeds", "--sweep-file", sweep_file,
           *common, *small))  # fmt: skip

    # Evaluation needs nothing but the run: its store, annotations and task are in it (the
    # failure reasons match only pick-bottle's vocabulary, so a wrong task would be refused).
    ok(run("eval", run_dir, "--n-boot", "20"))
    metrics = json.loads((run_dir / "eval" / "metrics.json").read_text())
    assert metrics["episodes"]["evaluated"] == 2 and metrics["split"] == "val"
    ok(run("eval", sweep_dir, "--n-boot", "0"))

    sidecar = tmp_path / "weights.parquet"
    ok(run("weights", run_dir, "--dataset", data, "--scheme", "vf-mask", "--out", sidecar,
           "--v-bin-threshold", "0.5", "--fill"))  # fmt: skip
    table = pq.read_table(sidecar)
    assert table.num_rows == frames  # every frame of the dataset, keyed as LeRobot's frame table
    assert table.column("index").to_pylist() == list(range(frames))

    export = tmp_path / "critic"
    res = run("export", run_dir, "--out", export)
    ok(res)
    assert "warning" not in res.stderr  # paper-live needs no episode length

    with vf_serve_process(vf_exe, export) as (uri, log):
        replay = tmp_path / "replay"
        ok(run("replay", data, "--episode", "3", "--out", replay, "--server", uri,
               "--speed", "0"))  # fmt: skip
        answers = pq.read_table(replay / "answers.parquet")
        assert answers.num_rows >= 20 and {"v_mc", "p_fail"} <= set(answers.column_names)
    assert "Traceback" not in log[0]
