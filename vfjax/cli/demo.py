"""`vf demo`: the whole job on data the project makes itself, one `vf` command per step.

Each step runs the same command a user would run on their own dataset (the demo prints it), in
a subprocess, with its output in `DIR/logs/STEP.log`:

    sim      vf sim       a simulated ALOHA transfer-cube dataset with failures, retries, takeovers
    extract  vf extract   features of six views every 0.5 s into a feature store (DINOv3 when
                          its weights are given, else the pretrained EfficientNet-Lite0)
    train    vf train     the dual-head critic
    eval     vf eval      metrics, predictions, report with figures
    weights  vf weights   per-frame policy-training weights (vf-mask and awr)
    export   vf export    safetensors for the PyTorch serving path
    serve    vf serve     the live critic server (background), checked with GET /healthz
    replay   vf replay    one held-out episode streamed through the server at its real rate

A step that finished before with the same arguments is skipped (`logs/STEP.done` records its
seconds and arguments), so an interrupted demo continues where it stopped: the step that was
cut off continues (extraction and training resume) and every step after it runs again; a demo
rerun with other flags redoes the steps whose arguments changed and all after them. `--force`
starts over (it deletes only a directory that `vf demo` made). `DIR/report.md` collects the
results and links the step reports.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import typer

from vfjax.cli.encoder import FAMILY_NAMES, SIZE_NAMES
from vfjax.cli.errors import check
from vfjax.cli.sim import FPS_CHOICES
from vfjax.formats.errors import VfError

WEIGHTS_ENV = "VF_DINOV3_WEIGHTS"


@dataclass
class DemoSize:
    episodes: int = 32
    height: int = 120
    width: int = 160
    # The simulated dataset's frame rate (`vf sim --fps`): the critic's rows are every 0.5 s,
    # so 5 fps keeps every other frame and the dataset holds half the frames of 10 fps (the
    # simulation took as long: docs/benchmarks.md).
    fps: int = 5
    resolution: int | None = None  # None: `default_resolution` for the demo's encoder
    epochs: int = 40
    # A small dataset gives few steps per epoch (32 episodes: about 6), so the demo trains at a
    # higher peak rate than the paper's 1e-4 (measured: validation MSE 0.011 against 0.039).
    lr: float = 5e-4
    n_boot: int = 500
    replay_speed: float = (
        1.0  # 1: the recorded rate, as a robot would stream; 0: as fast as answered
    )


@dataclass
class Step:
    name: str
    args: list[str]
    done: Path | None = None  # set by Demo.run: logs/STEP.done, written once the step succeeded
    seconds: float | None = None
    skipped: bool = False


@dataclass
class Demo:
    out: Path
    size: DemoSize = field(default_factory=DemoSize)
    # The encoder (a family of features/encoders.py): efficientnet-lite0's ImageNet weights
    # install with the package; dinov3 takes `weights` (real DINOv3 weights) or random_init.
    encoder: str = "efficientnet-lite0"
    weights: Path | None = None
    random_init: bool = False  # a random-initialised encoder (fast; its features mean nothing)
    dinov3_size: str = "vit-s16"  # the random or .pth DINOv3's size
    log: Any = print
    steps: list[Step] = field(default_factory=list)
    shown_out: str | None = None  # --out as the user typed it, for the commands in the report

    @property
    def vf(self) -> list[str]:
        exe = shutil.which("vf", path=str(Path(sys.executable).parent)) or shutil.which("vf")
        return [exe] if exe else [sys.executable, "-m", "vfjax.cli"]

    rerun: bool = False  # a step ran in this invocation: every later one must run again too

    def current(self, step: Step) -> bool:
        """Whether `step` finished before with these same arguments, nothing before it rerun."""
        done = self.out / "logs" / f"{step.name}.done"
        if self.rerun or not done.is_file():
            return False
        lines = done.read_text().splitlines()
        try:
            return len(lines) > 1 and json.loads(lines[1]) == _key(step.args)
        except json.JSONDecodeError:
            return False

    def run(
        self,
        step: Step,
        *,
        output: Path | None = None,
        resume: list[str] | None = None,
        force: list[str] | None = None,
    ) -> None:
        """Run a step unless it finished before with the same arguments (and no step before it
        ran again). Where an earlier attempt left `output` behind, the step continues it with
        `resume` if it was cut off, or starts it over with `force` if its inputs or arguments
        changed (a demo resumed with other flags)."""
        self.steps.append(step)
        logs = self.out / "logs"
        step.done = logs / f"{step.name}.done"
        key = _key(step.args)
        if self.current(step):
            step.skipped = True
            step.seconds = _seconds(step.done)
            self.log(f"[{step.name}] done before, skipped: vf " + _shown(step.args))
            return
        if output is not None and output.exists():
            stale = self.rerun or step.done.exists()  # done before, but with other inputs
            extra = force if stale or resume is None else resume
            step.args = [*step.args, *(extra or [])]
        step.done.unlink(missing_ok=True)
        self.rerun = True
        self.log(f"[{step.name}] vf " + _shown(step.args))
        logs.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        with (logs / f"{step.name}.log").open("w") as f:
            proc = subprocess.run([*self.vf, *step.args], stdout=f, stderr=subprocess.STDOUT)
        step.seconds = time.perf_counter() - t0
        if proc.returncode != 0:
            tail = (logs / f"{step.name}.log").read_text()[-2000:]
            raise DemoError(
                f"step {step.name} failed (exit {proc.returncode}); its log is "
                f"{logs / (step.name + '.log')}:\n{tail}"
            )
        step.done.write_text(f"{step.seconds:.1f}\n{json.dumps(key)}\n")
        self.log(f"[{step.name}] {step.seconds:.0f} s")


def _key(args: list[str]) -> list[str]:
    """A step's arguments as recorded in its .done file: the server's port, which changes on
    every run, left out."""
    return ["..." if i and args[i - 1] == "--server" else a for i, a in enumerate(args)]


def _shown(args: list[str]) -> str:
    return " ".join(_quote(a) for a in args)


class DemoError(VfError):
    pass


def _seconds(done: Path) -> float | None:
    try:
        return float(done.read_text().split()[0])
    except (OSError, ValueError, IndexError):
        return None


def _quote(a: str) -> str:
    return f"'{a}'" if any(c in a for c in " ;&|") else a


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_healthy(url: str, proc: subprocess.Popen, timeout_s: float, log_path: Path) -> None:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout_s:
        if proc.poll() is not None:
            tail = log_path.read_text()[-2000:] if log_path.is_file() else ""
            raise DemoError(
                f"step serve failed: the server exited ({proc.returncode}); its log is "
                f"{log_path}:\n{tail}"
            )
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise DemoError(
        f"step serve failed: the server did not answer {url} within {timeout_s:.0f} s; its log "
        f"is {log_path}"
    )


def pick_replay_episode(metrics: dict) -> int | None:
    """A held-out episode to replay: the success-with-retry one if there is one (the most
    telling trace), else any signature's."""
    sigs = metrics.get("signatures", {})
    for name in ("success-with-retry", "early-collapse", "clean-success", "stuck-scratching"):
        if sigs.get(name):
            return int(sigs[name]["episode"])
    return None


def _read_json(path: Path, step: str) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DemoError(f"after step {step}: cannot read {path} ({e}); rerun with --force") from e


def _is_demo_dir(out: Path) -> bool:
    """Empty, or what `vf demo` writes: --force may delete it, nothing else."""
    return not any(out.iterdir()) or (out / "logs").is_dir() or (out / "report.md").is_file()


def run_demo(demo: Demo, force: bool = False) -> Path:
    demo.shown_out = demo.shown_out or str(demo.out)
    out = demo.out.absolute()
    demo.out = out
    if out.exists() and not out.is_dir():
        raise DemoError(f"--out {out} is a file")
    if out.exists() and not _is_demo_dir(out):
        raise DemoError(
            f"--out {out} holds files that are not a demo's (no logs/, no report.md); "
            "choose a new or empty directory"
        )
    if force and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    for partial in out.glob(".dataset.partial-*"):  # a simulation killed before it finished
        shutil.rmtree(partial, ignore_errors=True)
    from vfjax.run import has_checkpoint

    s = demo.size
    dataset, store, run_dir = out / "dataset", out / "store", out / "run"
    t_start = time.perf_counter()
    demo.run(Step("sim", ["sim", "--task", "transfer-cube", "--out", str(dataset),
                          "--episodes", str(s.episodes), "--height", str(s.height),
                          "--width", str(s.width),
                          # vf sim's own default left out: a demo made before is still current
                          *(["--fps", str(s.fps)] if s.fps != 10 else [])]),
             output=dataset, force=["--force"])  # fmt: skip
    resolution = s.resolution or default_resolution(demo.encoder, demo.random_init, s.height)
    enc = ["--encoder", demo.encoder]
    if demo.random_init:
        enc += ["--random-init"]
    elif demo.weights is not None:
        enc += ["--encoder-weights", str(demo.weights)]
    # Meta's .pth names no size (a Hugging Face folder does); a random DINOv3 needs one too.
    if demo.encoder == "dinov3" and (demo.random_init or (demo.weights and demo.weights.is_file())):
        enc += ["--encoder-size", demo.dinov3_size]
    # An interrupted extraction resumes by itself when run again with the same arguments.
    demo.run(Step("extract", ["extract", f"{dataset}=rollout", "--out", str(store), *enc,
                              "--resolution", str(resolution)]),
             output=store, resume=[], force=["--force"])  # fmt: skip
    store_meta = _read_json(store / "meta.json", "extract")
    view_dim = store_meta["view_dim"]
    # Hold out one episode of each kind the simulator made (clean, retry, collapse, stuck,
    # takeover, expert), so that the report shows every signature; a seeded random split of a
    # small set can leave out every failure.
    val = held_out_by_kind(dataset, store_meta)
    demo.run(Step("train", ["train", str(store), "--out", str(run_dir), "--config", "sim-aloha",
                            "--set", f"model.view_dim={view_dim}",
                            "--set", f"train.warmup_epochs={2 if s.epochs > 4 else 1}",
                            "--set", f"train.max_epochs={s.epochs}", "--set", "train.patience=10",
                            "--set", f"train.lr={s.lr}",
                            *[a for e in val for a in ("--val-episode", str(e))]]),
             output=run_dir, force=["--force"],
             # cut off after a checkpoint: continue it; before the first one: start over
             resume=["--resume"] if has_checkpoint(run_dir) else ["--force"])  # fmt: skip
    demo.run(Step("eval", ["eval", str(run_dir), "--n-boot", str(s.n_boot)]))
    metrics = _read_json(run_dir / "eval" / "metrics.json", "eval")
    episode = pick_replay_episode(metrics)
    ep_table = store_meta["episodes"]
    if episode is not None and episode not in ep_table["episode"]:
        raise DemoError(f"{store / 'meta.json'}: no episode {episode}, which eval chose to replay")
    dataset_episode = (
        int(ep_table["episode_index"][ep_table["episode"].index(episode)])
        if episode is not None
        else 0
    )
    for scheme in ("vf-mask", "awr"):
        demo.run(Step(f"weights-{scheme}", ["weights", str(run_dir), "--dataset", str(dataset),
                                            "--scheme", scheme,
                                            "--out", str(out / f"weights-{scheme}.parquet"),
                                            "--plot-episode", str(_takeover_episode(dataset)),
                                            "--force"]))  # fmt: skip
    demo.run(Step("export", ["export", str(run_dir), "--out", str(out / "export"), "--force"]))

    replay_dir = out / "replay"

    def replay_step(server: str) -> Step:
        return Step("replay", ["replay", str(dataset), "--episode", str(dataset_episode),
                               "--out", str(replay_dir), "--force",
                               "--speed", str(s.replay_speed), "--server", server])  # fmt: skip

    if not demo.current(replay_step("...")):
        port = _free_port()
        serve = ["serve", str(out / "export"), "--host", "127.0.0.1", "--port", str(port)]
        if demo.weights and not demo.random_init:
            serve += ["--encoder-weights", str(demo.weights)]
        log_path = out / "logs" / "serve.log"
        demo.log("[serve] vf " + " ".join(serve) + "   (in the background)")
        t0 = time.perf_counter()
        with log_path.open("w") as f:
            proc = subprocess.Popen([*demo.vf, *serve], stdout=f, stderr=subprocess.STDOUT)
        try:
            _wait_healthy(f"http://127.0.0.1:{port}/healthz", proc, 180, log_path)
            seconds = time.perf_counter() - t0
            demo.steps.append(Step("serve", serve, out / "logs" / "serve.done", seconds))
            (out / "logs" / "serve.done").write_text(f"{seconds:.1f}\n{json.dumps(serve)}\n")
            demo.run(replay_step(f"ws://127.0.0.1:{port}"))
        finally:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
    else:
        serve_done = out / "logs" / "serve.done"
        lines = serve_done.read_text().splitlines() if serve_done.exists() else []
        args = json.loads(lines[1]) if len(lines) > 1 else ["serve", "..."]
        demo.steps.append(Step("serve", args, serve_done, _seconds(serve_done), skipped=True))
        demo.log("[serve] done before, skipped")
        demo.run(replay_step("..."))
    wall = time.perf_counter() - t_start
    total = sum(st.seconds or 0.0 for st in demo.steps)
    return write_demo_report(demo, metrics, episode, dataset_episode, total, wall)


def held_out_by_kind(dataset: Path, store_meta: dict, seed: int = 0) -> list[int]:
    """Store episode ids to validate on: one of each episode kind of `vf sim`'s episodes.csv
    (kinds with a single episode stay in training)."""
    import csv
    import random

    with (dataset / "annotations" / "episodes.csv").open() as f:
        kinds: dict[str, list[int]] = {}
        for row in csv.DictReader(f):
            kinds.setdefault(row["kind"], []).append(int(row["episode"]))
    ep = store_meta["episodes"]
    to_store = dict(zip(ep["episode_index"], ep["episode"], strict=True))
    rng = random.Random(seed)
    return sorted(
        int(to_store[rng.choice(ids)])
        for _, ids in sorted(kinds.items())
        if len(ids) >= 2 and all(i in to_store for i in ids)
    )


def _takeover_episode(dataset: Path) -> int:
    """The first episode of the simulated set with a takeover (for the weights figure)."""
    import csv

    with (dataset / "annotations" / "episodes.csv").open() as f:
        for row in csv.DictReader(f):
            if row["source"] == "hil":
                return int(row["episode"])
    return 0


def _weights_summary(path: Path) -> dict | None:
    p = path.with_name(path.stem + ".summary.json")
    return json.loads(p.read_text()) if p.is_file() else None


def write_demo_report(
    demo: Demo, metrics: dict, episode, dataset_episode, total_s, wall_s=None
) -> Path:
    from vfjax.report import fmt

    out = demo.out
    v, d = metrics["value"], metrics["detection"]
    random_init = metrics["random_init_encoder"]
    lines = ["# vf demo", ""]
    family = store_family(out / "store")
    if random_init:
        lines += [
            "> **The encoder was random-initialised** (no DINOv3 weights were given: pass "
            f"`--encoder-weights` or set `{WEIGHTS_ENV}`). Its features carry no visual meaning, so the "
            "figures below show the pipeline working end to end, not how well ValueFormer "
            "reads real images; the joint state and the time features still carry the task's "
            "progress.",
            "",
        ]
    elif family != "dinov3":
        lines += [
            f"> **The encoder is {family}, ImageNet-supervised, not the paper's DINOv3** (its "
            "weights install with the package; pass `--encoder-weights` or set "
            f"`{WEIGHTS_ENV}` for DINOv3). It sees: its features tell images apart, but it was "
            "trained to name objects, not to read a task's progress.",
            "",
        ]
    lines += [
        f"Encoder: {metrics['encoder']}", "",
        f"Every step of the job on a simulated ALOHA transfer-cube dataset of "
        f"{demo.size.episodes} episodes made by `vf sim` (failures, retries and operator "
        f"takeovers with known ground truth); its steps took {total_s / 60:.1f} min.", "",
        "## Headline", "",
        "| figure | value |", "|---|---|",
        f"| validation MSE of V_mc | {fmt(v['mse'])} |",
        f"| validation MAE | {fmt(v['mae'])} |",
        f"| Delta V (success - failure) | {fmt(v['delta_v'])} |",
        f"| AUROC of p_fail | {fmt(d['auroc'])} |",
        f"| average precision | {fmt(d['average_precision'])} |",
        f"| alert threshold (matched {d['fpr_target']:.0%} FPR) | {fmt(d['threshold'])} |",
        f"| mistake onsets flagged (within {d['window_s']:.0f} s) | {fmt(d['detected_share'])} |",
        f"| false alarms per minute | {fmt(d['false_alarms_per_minute'])} |",
        "", "Full evaluation report: [run/eval/report.md](run/eval/report.md).", "",
        "## The four rollout signatures", "",
        "![signatures](run/eval/signatures.png)", "",
    ]  # fmt: skip
    found = [k for k, s in metrics["signatures"].items() if s]
    lines += [f"Found in the validation split: {', '.join(found) or 'none'}.", ""]
    lines += ["## Policy-training weights", ""]
    for scheme in ("vf-mask", "awr"):
        s = _weights_summary(out / f"weights-{scheme}.parquet")
        if s:
            aw = s.get("autonomous_weight", {})
            lines.append(
                f"- `{scheme}`: p_eff {fmt(s.get('p_eff'))}, masked share "
                f"{fmt(s.get('masked_share'))}, autonomous weights median "
                f"{fmt(aw.get('median'))} (range {fmt(aw.get('min'))} to {fmt(aw.get('max'))}); "
                f"sidecar `weights-{scheme}.parquet`."
            )
    figs = sorted(out.glob("weights-vf-mask.episode_*.png"))
    if figs:
        lines += ["", f"![weights]({figs[0].name})"]
    lines += ["", "## Live critic: a replayed episode", ""]
    if (out / "replay" / "monitor.png").is_file():
        lines += [
            f"Store episode {episode} (dataset episode {dataset_episode}) streamed through "
            "`vf serve` at its recorded rate by `vf replay`, as a policy client would. Green: "
            "V_mc; orange: p_fail; the line: the alert threshold.", "",
            "![monitor](replay/monitor.png)", "",
        ]  # fmt: skip
    lines += ["## The steps (run them on your own LeRobot dataset)", "",
              "| step | command | seconds |", "|---|---|---|"]  # fmt: skip
    shown = demo.shown_out or str(out)
    for st in demo.steps:
        secs = fmt(st.seconds, 1) if st.seconds is not None else "n/a"
        if st.skipped:
            secs += " (an earlier run)"
        cmd = " ".join(_quote(a) for a in st.args).replace(str(out), shown)
        lines.append(f"| {st.name} | `vf {cmd}` | {secs} |")
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    summary = {
        "report": str(path), "encoder": metrics["encoder"], "random_init": random_init,
        "value": v, "detection": d, "signatures": found,
        "alert_threshold": metrics["alert"]["threshold"],
        "weights": {k: _weights_summary(out / f"weights-{k}.parquet") for k in ("vf-mask", "awr")},
        "total_s": total_s, "wall_s_this_call": wall_s,
        "steps": [{"name": s.name, "seconds": s.seconds, "skipped": s.skipped} for s in demo.steps],
    }  # fmt: skip
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    return path


def store_family(store: Path) -> str:
    """The encoder family a demo's store was made with (before families: dinov3)."""
    try:
        enc = json.loads((store / "meta.json").read_text())["encoder"]
    except (OSError, json.JSONDecodeError, KeyError):
        return "dinov3"
    return enc.get("family") or "dinov3"


RANDOM_RESOLUTION = 32  # a random encoder's features mean nothing at any size: the fastest
REAL_WEIGHTS_RESOLUTION = 224  # the encoder's input size with real DINOv3 weights
LITE_MULTIPLE = (
    32  # EfficientNet-Lite0's total stride (features/encoders.py's; vfjax/ imports no torch)
)


def default_resolution(encoder: str, random_init: bool, height: int) -> int:
    """The demo's encoder input size: 32 px for a random encoder; real DINOv3 at 224; the
    pretrained EfficientNet-Lite0 at the simulated frames' height rounded up to its 32-px
    stride (120 -> 128): the pixels the camera has, and no more."""
    if random_init:
        return RANDOM_RESOLUTION
    if encoder == "dinov3":
        return REAL_WEIGHTS_RESOLUTION
    return -(-height // LITE_MULTIPLE) * LITE_MULTIPLE


def weights_from_env(flag: Path | None) -> Path | None:
    if flag is not None:
        return flag
    env = os.environ.get(WEIGHTS_ENV)
    return Path(env) if env else None


def demo(
    out: Annotated[Path, typer.Option(help="Directory for every artefact of the job.")] = Path(
        "demo"
    ),
    episodes: Annotated[int, typer.Option(help="Simulated episodes to make.")] = DemoSize.episodes,
    fps: Annotated[
        int, typer.Option(help="Frame rate of the simulated dataset (vf sim --fps).")
    ] = DemoSize.fps,
    epochs: Annotated[
        int, typer.Option(help="Training epochs (at most; early stopping).")
    ] = DemoSize.epochs,
    encoder: Annotated[
        str | None,
        typer.Option(
            help=f"The frozen encoder: {' or '.join(FAMILY_NAMES)} (default: dinov3 when its "
            "weights are given, else efficientnet-lite0, whose ImageNet weights install with the "
            "package)."
        ),
    ] = None,
    encoder_weights: Annotated[
        Path | None,
        typer.Option(
            help="Real DINOv3 weights (Hugging Face folder or Meta's .pth); default: "
            f"${WEIGHTS_ENV}, else the pretrained EfficientNet-Lite0 (the demo says so)."
        ),
    ] = None,
    random_init: Annotated[
        bool,
        typer.Option(
            help="A random-initialised encoder instead (fast; features carry no meaning)."
        ),
    ] = False,
    encoder_size: Annotated[
        str, typer.Option(help=f"DINOv3 size: {SIZE_NAMES}.")
    ] = Demo.dinov3_size,
    resolution: Annotated[
        int | None,
        typer.Option(
            help=f"Encoder input size in px (default: {RANDOM_RESOLUTION} for a random encoder, "
            "whose features mean nothing at any size; the frames' height rounded up to 32 px "
            f"for efficientnet-lite0 (128); {REAL_WEIGHTS_RESOLUTION} with DINOv3 weights)."
        ),
    ] = None,
    force: Annotated[bool, typer.Option(help="Delete --out first and start over.")] = False,
) -> None:
    """The whole job on data the project makes itself, from simulation to a live replay.

    Simulate, extract, train, evaluate, weight, export, serve and replay; ends with DIR/report.md.
    An interrupted demo continues where it stopped. Example:

        vf demo --out demo --encoder-weights DINOV3_DIR
    """
    check(epochs >= 2, f"--epochs must be >= 2 (one of warm-up), got {epochs}")
    rates = tuple(f for f in FPS_CHOICES if f >= 2)  # a frame at least every 0.5-s row
    check(fps in rates, f"--fps must be one of {rates}, got {fps}")
    check(
        episodes >= 8,
        f"--episodes must be >= 8 (train and validation need several), got {episodes}",
    )
    check(
        encoder is None or encoder in FAMILY_NAMES,
        f"--encoder must be {' or '.join(FAMILY_NAMES)}, got {encoder!r}",
    )
    w = None if random_init else weights_from_env(encoder_weights)
    check(
        not (random_init and encoder_weights), "--encoder-weights and --random-init are exclusive"
    )
    check(w is None or w.exists(), f"encoder weights {w} do not exist")
    encoder = encoder or ("dinov3" if w is not None or random_init else "efficientnet-lite0")
    check(
        encoder != "dinov3" or w is not None or random_init,
        f"--encoder dinov3 needs its weights (--encoder-weights or ${WEIGHTS_ENV}) or "
        "--random-init",
    )
    if random_init:
        typer.secho("note: a random-initialised encoder (--random-init); the report says so.",
                    fg="yellow")  # fmt: skip
    elif w is None:
        typer.secho(
            f"note: no DINOv3 weights given (--encoder-weights or ${WEIGHTS_ENV}): using "
            "EfficientNet-Lite0, ImageNet-supervised (its weights install with the package), "
            "not the paper's DINOv3; the report says so.",
            fg="yellow",
        )
    size = DemoSize(episodes=episodes, fps=fps, epochs=epochs, resolution=resolution)
    demo = Demo(out, size, encoder=encoder, weights=w, random_init=random_init,
                dinov3_size=encoder_size)  # fmt: skip
    report = run_demo(demo, force=force)
    print_summary(json.loads((report.parent / "summary.json").read_text()), report)


def print_summary(summary: dict, report: Path) -> None:
    """`vf demo`'s closing lines: the headline figures of DIR/summary.json."""
    v, d = summary["value"], summary["detection"]

    def f(x, spec=".3f"):
        return "n/a" if x is None else format(x, spec)

    typer.echo("")
    typer.echo(f"encoder: {summary['encoder']}")
    typer.echo(f"V_mc: val MSE {f(v['mse'], '.4g')}, MAE {f(v['mae'])}, Delta V {f(v['delta_v'])}")
    typer.echo(
        f"p_fail: AUROC {f(d['auroc'])}, AP {f(d['average_precision'])}, alert threshold "
        f"{f(d['threshold'])} (matched {d['fpr_target']:.0%} FPR)"
    )
    typer.echo(f"signatures found: {', '.join(summary['signatures']) or 'none'}")
    for scheme, s in summary["weights"].items():
        if s:
            typer.echo(
                f"weights {scheme}: p_eff {f(s.get('p_eff'))}, masked share "
                f"{f(s.get('masked_share'))}, median autonomous weight "
                f"{f((s.get('autonomous_weight') or {}).get('median'))}"
            )
    typer.echo(f"the steps took {summary['total_s'] / 60:.1f} min; report: {report}")
