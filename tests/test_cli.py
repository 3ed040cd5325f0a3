"""The `vf` command as a user runs it."""

import csv
import io
import json
import subprocess

import matplotlib.image
import numpy as np
import pytest
from typer.testing import CliRunner

from vfjax import labels_np
from vfjax.cli import app

runner = CliRunner()


def run(*args):
    return runner.invoke(app, list(args))


@pytest.mark.slow
def test_console_script_prints_the_success_curve(vf_exe):
    out = subprocess.run(
        [vf_exe, "labels", "show", "--frames", "147", "--n-stages", "6"],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    ).stdout
    rows = list(csv.DictReader(io.StringIO(out)))
    assert list(rows[0]) == ["k", "v_mc"]
    assert len(rows) == 147 and [int(r["k"]) for r in rows] == list(range(147))
    assert float(rows[0]["v_mc"]) == pytest.approx(0.2305, abs=5e-5)
    assert float(rows[-1]["v_mc"]) == 1.0


@pytest.mark.parametrize(
    "shape", ["mc-smooth", "outcome-scaled", "cliff", "c-linear", "c-late", "flat-zero"]
)
def test_labels_show_failure_matches_the_equations(shape):
    res = run(
        "labels",
        "show",
        "--frames",
        "60",
        "--n-stages",
        "6",
        "--stages-done",
        "2",
        "--shape",
        shape,
        "--gamma",
        "0.97",
    )
    assert res.exit_code == 0, res.output
    got = np.loadtxt(io.StringIO(res.stdout), delimiter=",", skiprows=1)[:, 1]
    np.testing.assert_allclose(
        got, labels_np.failure_label(shape, 60, 6, 2, 0.97), rtol=1e-5, atol=1e-7
    )


@pytest.mark.parametrize(
    "args, message",
    [
        (["--shape", "clif"], "did you mean 'cliff'"),
        (["--stages-done", "7"], "--stages-done must be in [0, 6]"),
        (["--gamma", "1.2"], "--gamma must be in (0, 1)"),
    ],
)
def test_labels_show_refuses_bad_flags_with_a_reason(args, message):
    res = run("labels", "show", "--frames", "10", "--n-stages", "6", *args)
    assert res.exit_code == 2
    assert message in res.output


def test_labels_plot_writes_a_png_and_will_not_overwrite(tmp_path):
    out = tmp_path / "figs" / "labels.png"
    res = run("labels", "plot", "--out", str(out))
    assert res.exit_code == 0, res.output
    image = matplotlib.image.imread(out)
    assert image.shape[0] > 300 and image.shape[1] > 800
    before = out.read_bytes()
    res = run("labels", "plot", "--out", str(out), "--gamma", "0.95")
    assert res.exit_code == 2 and "--force" in res.output
    assert out.read_bytes() == before
    assert run("labels", "plot", "--out", str(out), "--force").exit_code == 0
    assert [p.name for p in out.parent.iterdir()] == ["labels.png"]


def test_config_list_and_show():
    res = run("config", "list")
    assert res.exit_code == 0 and "paper-main" in res.stdout
    res = run("config", "show", "paper-main", "--set", "labels.gamma=0.95")
    assert res.exit_code == 0
    assert json.loads(res.stdout)["labels"]["gamma"] == 0.95
    res = run("config", "show", "paper-mian")
    assert res.exit_code == 2 and "did you mean 'paper-main'" in res.output


@pytest.mark.parametrize(
    "command", [[], ["labels"], ["labels", "show"], ["labels", "plot"], ["config", "show"]]
)
def test_every_command_explains_itself(command):
    res = run(*command, "--help")
    assert res.exit_code == 0
    assert "Usage" in res.output
    if command == ["labels", "show"]:
        assert "Stages completed before the failure" in res.output


G1 = "datasets/g1_pick_bottle_v21"


def test_annotations_check_summarises_a_valid_directory(shared_dir, tmp_path):
    (tmp_path / "failures.csv").write_text(
        "episode,t_fail,stages_done,reason\n3,10.5,,couldn't pick lettuce\n"
    )
    (tmp_path / "intervals.csv").write_text(
        "episode,outcome,start_1,end_1,stages_done,reason\n5,success,2.0,4.5,,regrasp of the bottle\n"
    )
    res = run(
        "annotations",
        "check",
        str(shared_dir / G1),
        "--annotations",
        str(tmp_path),
        "--source",
        "expert",
    )
    assert res.exit_code == 0, res.output
    assert "12 episodes" in res.stdout
    assert "12 (11 success, 1 failure)" in res.stdout
    assert "4: 1" in res.stdout and "1 successful episodes with a recovered mistake" in res.stdout
    res = run("annotations", "check", str(shared_dir / G1), "--annotations", str(tmp_path))
    assert "outcome unknown, left out: 10 episode(s)" in res.stdout


def test_annotations_check_lists_every_problem_with_file_and_line(shared_dir, tmp_path):
    (tmp_path / "failures.csv").write_text(
        "episode,t_fail,stages_done,reason\n3,1000,,couldn't pick lettuce\n44,1.0,2,two patties\n"
    )
    res = run("annotations", "check", str(shared_dir / G1), "--annotations", str(tmp_path))
    assert res.exit_code == 2
    assert "2 problem(s)" in res.output
    assert "failures.csv:2: episode 3: t_fail 1000.0 s is outside the episode" in res.output
    assert "failures.csv:3: episode 44: not in the dataset" in res.output
    res = run("annotations", "check", str(tmp_path), "--annotations", str(tmp_path))
    assert res.exit_code == 2 and str(tmp_path) in res.output
