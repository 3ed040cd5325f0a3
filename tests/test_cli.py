"""The `vf` command as a user runs it."""

import csv
import dataclasses
import importlib.util
import inspect
import io
import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from vfjax import labels_np
from vfjax.cli import COMMANDS, app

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
        "--task",
        "sandwich",
    )
    assert res.exit_code == 0, res.output
    assert "12 episodes" in res.stdout
    assert "12 (11 success, 1 failure)" in res.stdout
    assert "4: 1" in res.stdout and "1 successful episodes with a recovered mistake" in res.stdout
    res = run(
        "annotations", "check", str(shared_dir / G1), "--annotations", str(tmp_path),
        "--task", "sandwich",
    )  # fmt: skip
    assert "outcome unknown, left out: 10 episode(s)" in res.stdout


def test_annotations_check_lists_every_problem_with_file_and_line(shared_dir, tmp_path):
    (tmp_path / "failures.csv").write_text(
        "episode,t_fail,stages_done,reason\n3,1000,,couldn't pick lettuce\n44,1.0,2,two patties\n"
    )
    res = run(
        "annotations", "check", str(shared_dir / G1), "--annotations", str(tmp_path),
        "--task", "sandwich",
    )  # fmt: skip
    assert res.exit_code == 2
    assert "2 annotation problem(s)" in res.output
    assert "failures.csv:2: episode 3: t_fail 1000.0 s is outside the episode" in res.output
    assert "failures.csv:3: episode 44: not in the dataset" in res.output
    res = run("annotations", "check", str(tmp_path), "--annotations", str(tmp_path))
    assert res.exit_code == 2 and str(tmp_path) in res.output


# ------------------------------------------------------------------------ the app shell


JOB_ORDER = ["views", "task", "annotations", "annotate", "extract", "config", "labels", "train",
             "sweep", "eval", "weights", "progress", "filter", "export", "push", "serve", "replay",
             "sim", "demo"]  # fmt: skip
PANELS = ["1. Set up", "2. Features", "3. Train", "4. Evaluate", "Data of its own"]


def _help_rows(text: str) -> dict[str, str]:
    """The command panels of `vf --help`: each command's summary, its wrapped lines joined."""
    table = text[text.index("1. Set up") :]
    rows: dict[str, str] = {}
    for line in table.splitlines():
        m = re.match(r"^│ (\S+)?\s+(.*?)\s*│$", line)
        if not m:
            continue
        name, words = m.groups()
        if name:
            rows[name] = words
        elif rows:
            last = next(reversed(rows))
            rows[last] += " " + words
    return rows


def _leaf_commands():
    for name, target, _, _ in COMMANDS:
        if isinstance(target, typer.Typer):
            for info in target.registered_commands:
                yield [name, info.name or info.callback.__name__], info.callback
        else:
            yield [name], target


@pytest.mark.parametrize(
    "path, fn", list(_leaf_commands()), ids=lambda x: x if isinstance(x, str) else None
)
def test_every_command_shows_an_example_of_itself(path, fn):
    res = run(*path, "--help")
    assert res.exit_code == 0, res.output
    doc = inspect.getdoc(fn)
    example = next(p for p in doc.split("\n\n") if p.startswith("    vf "))  # one indented
    assert " ".join(example.split()) in " ".join(res.stdout.split())  # whole, after wrapping


def test_help_lists_the_steps_in_the_order_of_the_job_with_whole_summaries():
    res = run("--help")
    assert res.exit_code == 0
    rows = _help_rows(res.stdout)
    assert list(rows) == JOB_ORDER
    titles = [line for line in res.stdout.splitlines() if line.startswith("╭─ ")][1:]
    assert [t.removeprefix("╭─ ")[: len(p)] for t, p in zip(titles, PANELS, strict=True)] == PANELS
    for name, target, _, _ in COMMANDS:
        doc = target.info.help if isinstance(target, typer.Typer) else inspect.getdoc(target)
        first = " ".join(doc.split("\n\n")[0].split())
        assert rows[name] == first, name  # the whole first paragraph, not a cut
        assert rows[name].endswith("."), name


# Run in a fresh interpreter: each command of `args`, then which heavy modules got imported.
_PROBE = """
import json, sys
from vfjax.cli import app
codes = []
for args in json.loads(sys.argv[1]):
    try:
        app(args, prog_name="vf")
    except SystemExit as e:
        codes.append(e.code)
heavy = sorted({m.split(".")[0] for m in sys.modules} & {"jax", "flax", "optax", "torch"})
print(json.dumps({"codes": codes, "heavy": heavy}))
"""


def _probe(commands, setup=""):
    proc = subprocess.run(
        [sys.executable, "-c", setup + _PROBE, json.dumps(commands)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.splitlines()[-1]), proc.stderr


def test_help_config_and_argument_errors_answer_without_jax_or_torch(tmp_path):
    ok = [["--help"], ["config", "list"], ["config", "show", "paper-main"], ["labels", "--help"],
          ["task", "init", "--out", str(tmp_path / "task.toml")]]  # fmt: skip
    refused = [
        ["config", "show", "paper-mian"],
        ["labels", "show", "--frames", "0", "--n-stages", "6"],
        ["labels", "plot", "--out", str(tmp_path / "x.png"), "--n-stages", "3"],
        ["annotations", "check", str(tmp_path), "--annotations", str(tmp_path / "none")],
        ["train", str(tmp_path)],  # --out missing: typer's own usage error
        ["eval", str(tmp_path), "--fpr", "2"],
        ["demo", "--epochs", "1"],
        ["extract", str(tmp_path), "--out", str(tmp_path / "s")],  # no weights
        ["serve", str(tmp_path), "--threshold-rule", "best"],
        ["replay", str(tmp_path), "--episode", "0", "--out", str(tmp_path), "--speed", "-1"],
        ["sim", "--task", "stacking", "--out", str(tmp_path / "d")],
        ["labels", "show", "--frames", "5", "--n-stages", "4", "--shape", "clif"],
        ["sweep", str(tmp_path), "--out", str(tmp_path / "w"), "--sweep", "seedz"],
        ["train", str(tmp_path), "--out", str(tmp_path / "r"), "--task-file", str(tmp_path / "t")],
        ["config", "show", "paper-live", "--set", "train.pos_weight_clip=0.1"],
        ["task", "check", str(tmp_path / "missing.toml")],
        ["views", "init", str(tmp_path), "--out", str(tmp_path / "v.toml")],
        ["annotations", "init", str(tmp_path)],
    ]
    result, stderr = _probe(ok + refused)
    assert result["codes"] == [0] * len(ok) + [2] * len(refused), stderr
    assert result["heavy"] == []
    assert "Traceback" not in stderr


@pytest.mark.parametrize(
    "missing, args, extra",
    [
        ("jax", ["labels", "show", "--frames", "3", "--n-stages", "2"], "jax"),
        ("torch", ["extract", "DATASET", "--out", "STORE", "--random-init"], "torch"),
        ("mujoco", ["sim", "--task", "insertion", "--out", "OUT"], "sim"),
    ],
)
def test_a_missing_extra_is_named_in_one_line(tmp_path, missing, args, extra):
    if importlib.util.find_spec("datasets") is None and extra == "sim":
        pytest.skip("vf sim imports datasets before MuJoCo")
    args = [str(tmp_path / a) if a.isupper() else a for a in args]
    setup = f"import sys\nsys.modules[{missing!r}] = None  # as if not installed\n"
    result, stderr = _probe([args], setup)
    assert result["codes"] == [2]
    lines = stderr.strip().splitlines()
    assert lines[-1] == (
        f"error: {missing} is not installed (this command needs the {extra} extra): "
        f"pip install 'vfjax[{extra}]'"
    ), stderr


def test_every_extra_a_command_names_is_one_of_pyproject():
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    declared = set(pyproject["project"]["optional-dependencies"])
    assert {e for _, _, extras, _ in COMMANDS for e in extras} <= declared


def test_an_error_is_one_red_line_and_a_bug_keeps_its_traceback(tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    res = runner.invoke(app, ["labels", "plot", "--out", str(blocker / "labels.png")], color=True)
    assert res.exit_code == 2
    assert res.stderr.startswith("\x1b[31merror: ") and "Traceback" not in res.stderr
    assert str(blocker) in res.stderr and res.stdout == ""

    def bug(name):
        raise KeyError(name)

    monkeypatch.setattr("vfjax.config.get_config", bug)
    res = run("config", "show", "paper-main")
    assert isinstance(res.exception, KeyError) and res.exit_code == 1


# ------------------------------------------------- options that restate a library default
# Where the library module is light (vfjax.config, vfjax.cli.demo), the option takes its
# default from it; where it imports jax, torch or MuJoCo, these tests compare the two.


def _defaults(fn) -> dict:
    return {
        name: p.default
        for name, p in inspect.signature(fn).parameters.items()
        if p.default is not inspect.Parameter.empty
    }


def _fields(cls) -> dict:
    return {f.name: f.default for f in dataclasses.fields(cls)}


def _same(cli: dict, lib: dict, names: dict[str, str]) -> None:
    assert {c: cli[c] for c in names} == {c: lib[n] for c, n in names.items()}


def test_jax_side_options_restate_the_library_defaults():
    from vfjax.cli import evaluate, labels, serve, train
    from vfjax.eval_run import evaluate_run, evaluate_sweep
    from vfjax.export import export_run
    from vfjax.plots import plot_label_shapes
    from vfjax.sweep import run_sweep
    from vfjax.sweeps import Sweep

    same = dict(frames="frames", n_stages="n_stages", gamma="gamma")
    _same(_defaults(labels.labels_plot), _defaults(plot_label_shapes), same)
    _same(_defaults(train.train), _fields(Sweep), {"config": "base"})
    _same(_defaults(train.sweep), _defaults(run_sweep), {"chunk": "chunk"})
    same = dict(fpr="fpr", sustain="sustain", window="window_s", n_boot="n_boot")
    _same(_defaults(evaluate.eval_), _defaults(evaluate_run), same)
    assert evaluate.SWEEP_MAX_BOOT == _defaults(evaluate_sweep)["n_boot"]
    same = dict(member="member", ensemble="ensemble", force="force")
    _same(_defaults(serve.export), _defaults(export_run), same)


@pytest.mark.torch
def test_torch_side_options_restate_the_library_defaults():
    pytest.importorskip("torch")
    from features import dinov3, encoders
    from features.extract import Options
    from features.replay import replay
    from features.serve import CriticServer, ServeOptions, build_encoder
    from vfjax.cli import extract, serve
    from vfjax.client import CriticClient

    cli = _defaults(extract.extract)
    options = dict(stride_s="stride_s", batch_size="batch_size", features_dtype="features_dtype",
                   skip_bad_episodes="skip_bad_episodes", force="force",
                   decode_ahead="prefetch")  # fmt: skip
    _same(cli, _fields(Options), options)
    _same(cli, _defaults(encoders.load_encoder),
          {"encoder": "name", "seed": "seed", "encoder_size": "size"})  # fmt: skip
    _same(cli, _defaults(encoders.ViewEncoder.__init__), {"bf16": "bf16", "tf32": "tf32"})
    # No size or resolution given: the family's own (DINOv3: the paper's ViT-L/16 at 512 px).
    default = encoders.family(cli["encoder"])
    assert cli["encoder_size"] is None and cli["resolution"] is None
    assert (default.default_size, default.default_resolution) == (
        dinov3.DEFAULT_SIZE, dinov3.DEFAULT_RESOLUTION,
    )  # fmt: skip

    cli = _defaults(serve.serve)
    _same(cli, _defaults(CriticServer.__init__), {"host": "host", "port": "port"})
    _same(cli, _defaults(build_encoder), {"bf16": "bf16", "tf32": "tf32"})
    same = dict(p_fail_threshold="threshold", threshold_rule="threshold_rule", sustain="sustain",
                duration_s="duration_s", max_sessions="max_sessions")  # fmt: skip
    _same(cli, _fields(ServeOptions), same)
    assert int(cli["max_message_mb"] * (1 << 20)) == _fields(ServeOptions)["max_message_bytes"]

    cli = _defaults(serve.replay)
    same = dict(speed="speed", send_duration="send_duration", force="force")
    _same(cli, _defaults(replay), same)
    assert cli["server"] == _defaults(CriticClient.__init__)["uri"]
    assert cli["server"].endswith(f":{_defaults(serve.serve)['port']}")


def test_sim_options_restate_the_generator_defaults():
    pytest.importorskip("mujoco")
    from features.sim import episodes, generate
    from vfjax.cli import sim

    cli, lib = _defaults(sim.sim), _defaults(generate.generate)
    _same(cli, lib, {"seed": "seed", "fps": "fps", "max_s": "max_s", "vcodec": "vcodec"})
    assert (cli["height"], cli["width"]) == lib["camera_hw"]
    assert episodes.parse_mix(cli["mix"]) == episodes.DEFAULT_MIX
