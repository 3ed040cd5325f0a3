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
