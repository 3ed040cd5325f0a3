"""Kill anywhere, lose nothing: each long `vf` command SIGKILLed at seeded random points, rerun.

For each command (extract, train, sweep, sim, weights, export) on tiny inputs the tests know how
to make (tests/tiny_lerobot.py), the driver runs the real `vf` console script once uninterrupted
(the reference, timed), then N trials: the same command in a fresh output, SIGKILLed after a
delay drawn uniformly from [0, the reference's wall time]; what the kill left is read the way a
later reader reads it (it must be absent, refused by its reader, or whole and equal to the
reference); the command is rerun the way a user would (`--resume` for train and sweep, the same
command for extract, `--force` over an existing output for sim, weights and export); the result
is compared with the reference, bit for bit where the computation is deterministic. Re-done
work is counted where it shows: extraction's journal (episodes finished before the kill that the
rerun encoded again), training's checkpoints (epochs finished before the kill that the rerun
trained again). Every other trial of extract, sim, weights and export runs with `--force` over
a copy of the reference: the kill must leave the old output whole. With `--after-output` the
kill comes after the trial's own first output (a run's: its first checkpoint), by a delay
uniform over the time the reference ran after its own: on these tiny inputs most of a run is
imports and compiling, and this is the part where a kill can cut a write.

    python experiments/kill_anywhere.py --trials 10 --seed 0 --out /tmp/kill
    python experiments/kill_anywhere.py --commands weights,export --trials 3 --after-output

It prints a table per command and writes OUT/report.json. Inputs: a LeRobot v3.0 dataset from
lerobot's own writer (7 episodes of 20 to 38 frames, one 16 x 16 camera, a takeover flag), the
store `vf extract` makes of it (random-initialised ViT-S/16 at 32 px), a run `vf train` makes of
that store (`tiny`, 4 epochs) and its `vf eval` predictions (for `vf weights`); the sim is two
episodes at 32 x 40 px.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VF = str(Path(sys.executable).parent / "vf")
ENV = {
    **os.environ,
    "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu"),
    "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
    "HF_HUB_OFFLINE": "1",
    "HF_DATASETS_OFFLINE": "1",
    "TRANSFORMERS_OFFLINE": "1",
    "WANDB_MODE": "disabled",
    "MPLBACKEND": "Agg",
    "SVT_LOG": "1",
}
COMMANDS = ("extract", "train", "sweep", "sim", "weights", "export")
VIEWS = '[[views]]\nname = "cam_high"\ncamera = "observation.images.cam_high"\n'
FAILURES = "episode,t_fail,stages_done,reason\n3,1.0,1,missed the grasp\n6,2.0,2,dropped it\n"
LENGTHS = (20, 24, 28, 32, 36, 38, 30)  # at most 7: tiny_lerobot tints episode e by 40 e
TRAIN_SETTINGS = ("--config", "tiny", "--set", "train.max_epochs=4", "--set", "train.patience=4",
                  "--set", "data.task=insertion")  # fmt: skip
SWEEP_FILE = """
from vfjax.sweeps import Group, Sweep

SWEEPS = {"two": Sweep("two", "two seeds", (Group("seeds", members=({"seed": 0}, {"seed": 1})),))}
"""


def _tiny_lerobot():
    """tests/tiny_lerobot.py (the tests' LeRobot writer, on lerobot's own formats), loaded from
    its file: experiments never edit sys.path (tests/test_layering.py)."""
    import importlib.util

    if "tiny_lerobot" in sys.modules:
        return sys.modules["tiny_lerobot"]
    spec = importlib.util.spec_from_file_location(
        "tiny_lerobot", ROOT / "tests" / "tiny_lerobot.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def vf(*args, check: bool = True, timeout: float = 600) -> subprocess.CompletedProcess:
    cmd = [VF, *map(str, args)]
    res = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=timeout)
    if check and res.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stderr[-3000:]}")
    return res


# ------------------------------------------------------------------------------------- inputs


@dataclasses.dataclass
class Inputs:
    """What the commands read. By default each is made once, by the real commands where they
    exist (the chain dataset -> extract -> train -> eval); a caller (tests/test_kill_anywhere.py)
    may name its own instead."""

    work: Path
    store: Path | None = None  # what train and sweep read (default: the extract reference)
    annotations: Path | None = None
    train_settings: tuple[str, ...] = TRAIN_SETTINGS
    run: Path | None = None  # what export reads (default: the train reference)
    scored_run: Path | None = None  # a run with eval/predictions.parquet, for weights
    dataset: Path | None = None  # what extract and weights read

    def __post_init__(self):
        self.work = Path(self.work).absolute()
        refs = self.work / "refs"
        self.store = self.store or refs / "extract"
        self.run = self.run or refs / "train"
        self.dataset = self.dataset or self.work / "dataset"
        self.annotations = self.annotations or self.work / "annotations"
        self.views = self.work / "views.toml"
        self.sweeps = self.work / "sweeps.py"

    def make(self) -> None:
        self.work.mkdir(parents=True, exist_ok=True)
        self.views.write_text(VIEWS)
        self.sweeps.write_text(SWEEP_FILE)
        if not self.annotations.is_dir():
            self.annotations.mkdir()
            (self.annotations / "failures.csv").write_text(FAILURES)
        if not (self.dataset / "meta" / "info.json").is_file():
            tiny = _tiny_lerobot()
            shutil.rmtree(self.dataset, ignore_errors=True)
            tiny.write_v30(self.dataset, lengths=LENGTHS, cameras=("cam_high",), size=(16, 16))

    def scored(self) -> Path:
        """A run with `vf eval`'s predictions (what `vf weights` reads): by default a copy of
        the train reference. A copy: on this tiny validation split evaluation finds no alert
        threshold, which `vf export` refuses, so the export reads the run without one."""
        if self.scored_run is None:
            self.scored_run = self.work / "refs" / "train-evaluated"
            if not (self.scored_run / "eval" / "predictions.parquet").is_file():
                shutil.rmtree(self.scored_run, ignore_errors=True)
                shutil.copytree(self.run, self.scored_run)
                vf("eval", self.scored_run, "--n-boot", "0")
        return self.scored_run


def _store_args(inp: Inputs, out: Path) -> list:
    return [
        "extract", f"{inp.dataset}=rollout", "--views", inp.views, "--random-init",
        "--encoder-size", "vit-s16", "--resolution", "32", "--batch-size", "8", "--out", out,
    ]  # fmt: skip


def _train_args(inp: Inputs, out: Path) -> list:
    return ["train", inp.store, "--out", out, "--annotations", inp.annotations,
            *inp.train_settings]  # fmt: skip


def _sweep_args(inp: Inputs, out: Path) -> list:
    return ["sweep", inp.store, "--out", out, "--sweep", "two", "--sweep-file", inp.sweeps,
            "--chunk", "1", "--annotations", inp.annotations, *inp.train_settings]  # fmt: skip


def _sim_args(inp: Inputs, out: Path) -> list:
    return ["sim", "--task", "transfer-cube", "--episodes", "2", "--mix", "clean=1,takeover=1",
            "--height", "32", "--width", "40", "--vcodec", "h264", "--out", out]  # fmt: skip


def _weights_args(inp: Inputs, out: Path) -> list:
    return ["weights", inp.scored(), "--dataset", inp.dataset, "--scheme", "awr", "--out",
            out / "w.parquet"]  # fmt: skip


def _export_args(inp: Inputs, out: Path) -> list:
    return ["export", inp.run, "--out", out]


# --------------------------------------------------------------- what a kill left, and readers


class Partial(AssertionError):
    """A reader took a partial output for a whole one (the failure this driver looks for)."""


def _strip_created(meta: dict) -> dict:
    return {k: v for k, v in meta.items() if k != "created"}


def read_store(out: Path) -> str:
    from vfjax.formats.store import StoreError, open_store

    if not out.exists():
        return "absent"
    try:
        open_store(str(out))
    except StoreError:
        return "refused"
    return "whole"


def compare_store(ref: Path, out: Path) -> list[str]:
    from vfjax.formats.store import open_store

    a, b = open_store(str(ref)), open_store(str(out))
    diffs = []
    if json.dumps(_strip_created(a.meta), sort_keys=True) != json.dumps(
        _strip_created(b.meta), sort_keys=True
    ):
        diffs.append("meta.json")
    for name, value in a.load().items():
        if not np.array_equal(np.asarray(b.read(name)), value):
            diffs.append(f"array {name}")
    return diffs


def _history(run: Path) -> list[dict]:
    """history.csv without its timing column (windows_per_s is measured, not computed)."""
    with (run / "history.csv").open() as f:
        return [{k: v for k, v in r.items() if k != "windows_per_s"} for r in csv.DictReader(f)]


def _params(run: Path):
    import jax

    from vfjax.run import load_best_params
    from vfjax.rundir import load_run

    info = load_run(run)
    return jax.tree.leaves(load_best_params(run, info.cfg, info.n_members))


def _ckpt_meta(run: Path) -> dict:
    """The latest checkpoint's `meta` item (epoch, best, history) without wall times."""
    import orbax.checkpoint as ocp

    manager = ocp.CheckpointManager(run / "checkpoints", item_names=("state", "best", "meta"))
    meta = manager.restore(
        manager.latest_step(), args=ocp.args.Composite(meta=ocp.args.JsonRestore())
    ).meta
    manager.close()
    meta["history"] = [
        {k: v for k, v in h.items() if k not in ("wall_time", "windows_per_s")}
        for h in meta["history"]
    ]
    return meta


def read_run(out: Path) -> str:
    """A run is readable once it has a finished checkpoint ("checkpointed": what `vf eval` and
    `vf export` read, whole, though training may not have ended); then its best params must load
    and its history.csv (written after each checkpoint) must be whole rows."""
    from vfjax.run import has_checkpoint

    if not out.exists() or not any(out.iterdir()):
        return "absent"
    if not has_checkpoint(out):
        from vfjax.rundir import RunDirError, load_run

        try:
            load_run(out)
        except RunDirError:
            return "refused"
        return "refused"  # config without a checkpoint: vf eval/export say "no checkpoints yet"
    try:
        _params(out)
    except Exception as e:
        raise Partial(f"{out}: a finished checkpoint does not restore ({e})") from e
    if (out / "history.csv").exists():
        rows = _history(out)
        if any(None in r.values() or "" in r.values() for r in rows):
            raise Partial(f"{out}/history.csv has a cut row")
    return "checkpointed"


def compare_run(ref: Path, out: Path) -> list[str]:
    diffs = []
    if _history(ref) != _history(out):
        diffs.append("history.csv")
    if _ckpt_meta(ref) != _ckpt_meta(out):
        diffs.append("checkpoint meta")
    if not all(np.array_equal(x, y) for x, y in zip(_params(ref), _params(out), strict=True)):
        diffs.append("best params")
    for name in ("config.json", "assets.json"):
        if (ref / name).read_text() != (out / name).read_text():
            diffs.append(name)
    return diffs


def _sweep_runs(out: Path) -> list[Path]:
    return sorted(p for p in out.glob("*/chunk-*") if p.is_dir())


def _results(out: Path) -> list[dict]:
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r["run"] = str(Path(r["run"]).relative_to(out))
    return rows


def read_sweep(out: Path) -> str:
    if not out.exists() or not any(out.iterdir()):
        return "absent"
    for run in _sweep_runs(out):
        read_run(run)
    if not (out / "results.csv").exists():
        return "refused"  # vf eval SWEEP needs results.csv; the runs are read as runs
    _results(out)
    return "whole"


def compare_sweep(ref: Path, out: Path) -> list[str]:
    diffs = []
    if _results(ref) != _results(out):
        diffs.append("results.csv")
    for name in ("results.md", "sweep.json"):
        if (ref / name).read_text() != (out / name).read_text():
            diffs.append(name)
    runs = [p.relative_to(ref) for p in _sweep_runs(ref)]
    if runs != [p.relative_to(out) for p in _sweep_runs(out)]:
        return [*diffs, "run directories"]
    for rel in runs:
        diffs += [f"{rel}: {d}" for d in compare_run(ref / rel, out / rel)]
    return diffs


def read_sim(out: Path) -> str:
    from vfjax.formats.lerobot import read_lerobot_episodes

    if not out.exists():
        return "absent"
    try:
        eps = read_lerobot_episodes(out)
        json.loads((out / "annotations" / "sim.json").read_text())
    except Exception as e:
        raise Partial(f"{out} exists but does not read as a dataset ({e})") from e
    return "whole" if eps else "refused"


def _decode(path: Path) -> list[np.ndarray]:
    import av

    with av.open(str(path)) as c:
        return [fr.to_ndarray(format="rgb24") for fr in c.decode(video=0)]


def compare_sim(ref: Path, out: Path) -> list[str]:
    """As tests/test_sim_dataset.py's same-seed test: bytes, but decoded frames for videos,
    stats.json as JSON (lerobot writes its keys in set order), sim.json but for its timings."""
    files = sorted(p.relative_to(ref) for p in ref.rglob("*") if p.is_file())
    if files != sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file()):
        return ["file list"]
    diffs = []
    for rel in files:
        x, y = (ref / rel).read_bytes(), (out / rel).read_bytes()
        if x == y:
            continue
        if rel.suffix == ".mp4":
            a, b = _decode(ref / rel), _decode(out / rel)
            same = len(a) == len(b) and all(map(np.array_equal, a, b))
        elif rel.name == "stats.json":
            same = json.loads(x) == json.loads(y)
        elif rel.name == "sim.json":
            sx, sy = json.loads(x), json.loads(y)
            for s in (sx, sy):
                for k in ("render_s", "render_fps", "total_s"):
                    s["report"].pop(k)
            same = sx == sy
        else:
            same = False
        if not same:
            diffs.append(str(rel))
    return diffs


def read_weights(out: Path) -> str:
    import pyarrow.parquet as pq

    from vfjax.formats.predictions import read_sidecar_summary, summary_path

    side = out / "w.parquet"
    if not side.exists():
        return "absent"
    try:
        pq.read_table(side)
        read_sidecar_summary(side)
    except Exception as e:
        raise Partial(f"{side} exists but does not read ({e})") from e
    if summary_path(side).exists():
        json.loads(summary_path(side).read_text())
    return "whole"


def compare_weights(ref: Path, out: Path) -> list[str]:
    return [
        name
        for name in ("w.parquet", "w.summary.json")
        if not (out / name).exists() or (ref / name).read_bytes() != (out / name).read_bytes()
    ]


def read_export(out: Path) -> str:
    from vfjax.formats.export import ExportError, load_export_config, read_safetensors

    if not out.exists() or not any(out.iterdir()):
        return "absent"
    try:
        config = load_export_config(out)
    except ExportError:
        return "refused"
    try:
        tensors, _ = read_safetensors(out / "model.safetensors")
    except Exception as e:
        raise Partial(f"{out}: config.json beside unreadable weights ({e})") from e
    if len(tensors) != config["n_tensors"]:
        raise Partial(f"{out}: config.json beside weights of another export")
    return "whole"


def compare_export(ref: Path, out: Path) -> list[str]:
    from vfjax.formats.export import EXPORT_FILES

    files = sorted(p.name for p in out.iterdir())
    diffs = [] if files == sorted(EXPORT_FILES) else [f"files {files}"]
    return diffs + [
        n
        for n in EXPORT_FILES
        if (out / n).exists() and (ref / n).read_bytes() != (out / n).read_bytes()
    ]


# ------------------------------------------------------------------------ what was done again


def _markers(out: Path) -> int:
    """Episodes the journal marks finished (in --out, or in the replacement a forced run writes
    beside it)."""
    from vfjax.formats.store import EPISODE_MARKERS

    n = 0
    for where in (out, Path(str(out) + ".vf-replacing")):
        d = where / EPISODE_MARKERS
        n += len(list(d.glob("*.json"))) if d.is_dir() else 0
    return n


def _latest_epoch(run: Path) -> int:
    d = run / "checkpoints"
    steps = (
        [int(p.name) for p in d.iterdir() if p.is_dir() and p.name.isdigit()] if d.is_dir() else []
    )
    return max(steps, default=0)


def redone_extract(out: Path, at_kill: int, rerun: str) -> dict:
    """Episodes the journal marked finished before the kill that the rerun encoded again."""
    m = re.search(r"resumed: (\d+) episodes", rerun)
    resumed = int(m.group(1)) if m else 0
    return {"finished_at_kill": at_kill, "resumed": resumed, "redone": at_kill - resumed}


def redone_train(out: Path, at_kill: int, rerun: str) -> dict:
    """Epochs checkpointed before the kill that the rerun trained again."""
    m = re.search(r"resuming .* after epoch (\d+)", rerun)
    resumed = int(m.group(1)) if m else 0
    return {"finished_at_kill": at_kill, "resumed": resumed, "redone": at_kill - resumed}


def redone_sweep(out: Path, at_kill: int, rerun: str) -> dict:
    resumed = sum(int(x) for x in re.findall(r"resuming .* after epoch (\d+)", rerun))
    return {"finished_at_kill": at_kill, "resumed": resumed, "redone": at_kill - resumed}


# ----------------------------------------------------------------------------- the commands


@dataclasses.dataclass(frozen=True)
class Command:
    name: str
    args: Callable[[Inputs, Path], list]  # the command line for an output
    target: Callable[[Path], Path]  # the directory a trial's output is in
    read: Callable[[Path], str]  # absent / refused / whole; raises Partial
    compare: Callable[[Path, Path], list[str]]  # differences from the reference
    rerun: Callable[[Path], list[str]]  # the flags a user adds to rerun after a kill
    progress: Callable[[Path], int] | None = None  # finished units visible at the kill
    redone: Callable[[Path, int, str], dict] | None = None
    # what the rerun must leave no trace of beside the output (a killed run's temporaries)
    litter: Callable[[Path], list[Path]] = lambda out: []
    # every other trial runs with --force over a copy of the reference: a kill must leave the
    # old output whole (the commands whose --force replaces; train and sweep's deletes first)
    over: bool = False
    # when its output first appears, for --after-output (a run's: its first checkpoint)
    appeared: Callable[[Path], bool] = lambda out: _appeared(out)


def _sim_litter(out: Path) -> list[Path]:
    return sorted(out.parent.glob(f".{out.name}.partial-*"))


def _weights_litter(out: Path) -> list[Path]:
    return sorted(out.glob("*.tmp")) if out.is_dir() else []


def _export_litter(out: Path) -> list[Path]:
    beside = [Path(f"{out}{s}") for s in (".vf-writing", ".vf-replaced")]
    return [p for p in beside if p.exists()] + (sorted(out.glob("*.tmp")) if out.is_dir() else [])


def _force_if_exists(out: Path) -> list[str]:
    return ["--force"] if out.exists() else []


def _resume_if_run(out: Path) -> list[str]:
    return ["--resume"] if out.exists() else []


def _sweep_epochs(out: Path) -> int:
    return sum(_latest_epoch(r) for r in _sweep_runs(out)) if out.exists() else 0


SPECS = {
    "extract": Command(
        "extract", _store_args, lambda out: out, read_store, compare_store, lambda out: [],
        _markers, redone_extract,
        lambda out: [p for p in (Path(f"{out}.vf-replacing"), Path(f"{out}.vf-replaced"))
                     if p.exists()],
        over=True,
    ),
    "train": Command(
        "train", _train_args, lambda out: out, read_run, compare_run, _resume_if_run,
        lambda out: _latest_epoch(out) if out.exists() else 0, redone_train,
        appeared=lambda out: _latest_epoch(out) > 0,
    ),
    "sweep": Command(
        "sweep", _sweep_args, lambda out: out, read_sweep, compare_sweep, lambda out: ["--resume"],
        _sweep_epochs, redone_sweep, appeared=lambda out: _sweep_epochs(out) > 0,
    ),
    "sim": Command(
        "sim", _sim_args, lambda out: out, read_sim, compare_sim, _force_if_exists,
        litter=_sim_litter, over=True,
    ),
    "weights": Command(
        "weights", _weights_args, lambda out: out, read_weights, compare_weights,
        lambda out: _force_if_exists(out / "w.parquet") or _force_if_exists(
            out / "w.summary.json"),
        litter=_weights_litter, over=True,
    ),
    "export": Command(
        "export", _export_args, lambda out: out, read_export, compare_export, _force_if_exists,
        litter=_export_litter, over=True,
    ),
}  # fmt: skip
ORDER = ("extract", "train", "weights", "export", "sweep", "sim")  # inputs come from earlier refs


def _appeared(out: Path) -> bool:
    """Whether a command has started writing its output (a file, or a directory's first entry)."""
    try:
        return out.exists() and (not out.is_dir() or any(out.iterdir()))
    except OSError:  # a directory renamed as it was listed
        return True


def reference(spec: Command, inp: Inputs) -> tuple[Path, float, float]:
    """The uninterrupted run: (its output, its wall time, when its output first appeared);
    reused with its times if it is there already."""
    out = inp.work / "refs" / spec.name
    stamp = inp.work / "refs" / f"{spec.name}.times.json"
    if stamp.exists() and out.exists():
        times = json.loads(stamp.read_text())
        return out, times["wall_s"], times["output_s"]
    shutil.rmtree(out, ignore_errors=True)
    out.parent.mkdir(parents=True, exist_ok=True)
    args = spec.args(inp, out)  # inputs made before the clock starts
    if spec.name == "weights":
        out.mkdir()
    t0, seen = time.perf_counter(), None
    proc = subprocess.Popen(
        [VF, *map(str, args)], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip
    while proc.poll() is None:
        if seen is None and spec.appeared(out):
            seen = time.perf_counter() - t0
        time.sleep(0.02)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, args))} failed:\n{proc.stderr.read()[-3000:]}")
    seen = wall if seen is None else seen
    stamp.write_text(json.dumps({"wall_s": round(wall, 3), "output_s": round(seen, 3)}))
    return out, wall, seen


def trial(
    spec: Command, inp: Inputs, ref: Path, window: tuple[float, float], rng: random.Random, k: int
) -> dict:
    """One trial: start, SIGKILL after a delay uniform over `window` (s), read what was left,
    rerun, compare with the reference `ref`."""
    out = inp.work / "trials" / spec.name / f"t{k:03d}"
    shutil.rmtree(out, ignore_errors=True)
    for p in spec.litter(out):
        shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink()
    out.parent.mkdir(parents=True, exist_ok=True)
    args = spec.args(inp, out)
    over = spec.over and k % 2 == 1
    if over:
        shutil.copytree(ref, out)
        args = [*args, "--force"]
    elif spec.name == "weights":
        out.mkdir()
    start, end = window
    delay = rng.uniform(0.0, end - start)  # after `start`, or after this run's first output
    rec: dict[str, Any] = {"trial": k, "over_old": over}
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [VF, *map(str, args)], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    if start > 0 and not over:  # --after-output: from when this run's output appears
        while proc.poll() is None and not spec.appeared(out):
            time.sleep(0.02)
        start = time.perf_counter() - t0
    try:
        proc.wait(timeout=max(0.0, start + delay - (time.perf_counter() - t0)))
        rec["killed"] = False  # it finished before its kill came
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        rec["killed"] = True
    rec["delay_s"] = round(time.perf_counter() - t0, 3)
    at_kill = spec.progress(out) if spec.progress else None
    try:
        rec["left"] = spec.read(spec.target(out))  # absent / refused / whole
    except Partial as e:
        rec.update(left="PARTIAL READ AS WHOLE", failure=str(e))
        return rec
    if over and rec["left"] != "whole":
        rec.update(failure=f"--force over a complete output, killed, left it {rec['left']}")
        return rec
    if rec["left"] == "whole" and (diffs := spec.compare(ref, out)):
        rec.update(failure=f"a whole-looking output differs from the reference: {diffs}")
        return rec
    flags = [] if over else spec.rerun(out)  # over: the same command, --force included
    t0 = time.perf_counter()
    res = vf(*args, *flags, check=False)
    if res.returncode == 2 and "nothing to resume (no such run)" in res.stderr:
        flags = []  # train killed before it made --out: the user runs it again without --resume
        res = vf(*args, check=False)
    rec.update(rerun_flags=flags, rerun_s=round(time.perf_counter() - t0, 2), rc=res.returncode)
    if res.returncode != 0:
        rec["failure"] = f"rerun {' '.join(flags)} exited {res.returncode}: {res.stderr[-500:]}"
        return rec
    diffs = spec.compare(ref, out)
    rec["equal"] = not diffs
    if diffs:
        rec["failure"] = f"rerun differs from the reference: {diffs}"
    if spec.redone is not None:
        rec["work"] = spec.redone(out, at_kill or 0, res.stdout + res.stderr)
        if rec["work"]["redone"] > 0:
            rec["failure"] = f"finished work done again: {rec['work']}"
    left = spec.litter(out)
    if left:
        rec["failure"] = f"a killed run's temporaries left behind: {[p.name for p in left]}"
    return rec


def summarize(name: str, ref_s: float, output_s: float, trials: list[dict]) -> dict:
    return {
        "command": name,
        "reference_s": round(ref_s, 2),
        "output_at_s": round(output_s, 2),
        "trials": len(trials),
        "over_old": sum(t["over_old"] for t in trials),
        "finished_before_kill": sum(not t["killed"] for t in trials),
        "killed_before_output": sum(
            t["killed"] and not t["over_old"] and t["left"] == "absent" for t in trials
        ),
        "killed_mid": sum(
            t["killed"] and not t["over_old"] and t["left"] in ("refused", "checkpointed", "whole")
            for t in trials
        ),
        "rerun_equal": sum(bool(t.get("equal")) and "failure" not in t for t in trials),
        "failures": sum("failure" in t for t in trials),
        "redone": sum(t.get("work", {}).get("redone", 0) for t in trials),
    }


COLUMNS = ("command", "reference_s", "output_at_s", "trials", "over_old", "finished_before_kill", "killed_before_output",
           "killed_mid", "rerun_equal", "failures", "redone")  # fmt: skip


def table(rows: list[dict]) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(str(r[c]) for c in COLUMNS) + " |" for r in rows]
    return "\n".join(lines)


def run(
    commands,
    trials: int,
    seed: int,
    out: Path,
    inputs: Inputs | None = None,
    after_output: bool = False,
    log=print,
) -> dict:
    """Every command of `commands`: its reference, then `trials` seeded kills and reruns;
    returns the report (also OUT/report.json). References other commands need are made too.

    The kills come after a delay uniform over [0, the reference's wall time], or with
    `after_output` uniform over [0, the reference's wall time after its first output] counted
    from the moment the trial's own output appears (a run's: its first checkpoint), the part
    where a kill can cut a write (on these tiny inputs most of a run is imports and
    compiling); a trial with --force over an old output counts from the reference's first
    output time instead."""
    out = Path(out).absolute()
    inp = inputs or Inputs(out)
    inp.make()
    needed = set(commands)
    if inputs is None and needed & {"train", "weights", "export", "sweep"}:
        needed |= {"extract"}
    if inputs is None and needed & {"weights", "export"}:
        needed |= {"train"}
    report: dict[str, Any] = {
        "seed": seed, "trials_per_command": trials, "after_output": after_output, "commands": {}
    }  # fmt: skip
    for name in (n for n in ORDER if n in needed):
        spec = SPECS[name]
        ref, wall, output_s = reference(spec, inp)
        if name not in commands:
            continue
        rng = random.Random(f"{seed}:{name}")
        window = (output_s if after_output else 0.0, wall)
        log(f"{name}: reference {wall:.1f} s (output from {output_s:.1f} s); {trials} trials")
        recs = []
        for k in range(trials):
            rec = trial(spec, inp, ref, window, rng, k)
            log(f"  {name} trial {k}: {json.dumps(rec)}")
            recs.append(rec)
        summary = summarize(name, wall, output_s, recs)
        report["commands"][name] = {"summary": summary, "trials": recs}
        (out / "report.json").write_text(json.dumps(report, indent=1) + "\n")
    rows = [report["commands"][n]["summary"] for n in ORDER if n in report["commands"]]
    log(table(rows))
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--commands", default=",".join(COMMANDS))
    ap.add_argument("--out", type=Path, default=Path("kill-anywhere"))
    ap.add_argument(
        "--after-output",
        action="store_true",
        help="kill after the trial's first output (by as long as the reference ran after its "
        "own), not from its start",
    )
    a = ap.parse_args()
    commands = [c.strip() for c in a.commands.split(",") if c.strip()]
    unknown = set(commands) - set(COMMANDS)
    if unknown:
        ap.error(f"unknown command(s) {sorted(unknown)}; known: {', '.join(COMMANDS)}")
    t0 = time.perf_counter()
    report = run(commands, a.trials, a.seed, a.out, after_output=a.after_output)
    print(f"report: {a.out / 'report.json'} ({time.perf_counter() - t0:.0f} s)")
    sys.exit(1 if any(c["summary"]["failures"] for c in report["commands"].values()) else 0)


if __name__ == "__main__":
    main()
