"""One command for a GPU: every benchmark at the paper's shapes on CUDA, a markdown table each.

`make bench-gpu` (`make setup-gpu`, which installs CUDA JAX, then `python
experiments/bench_gpu.py --out bench-gpu`) runs, in one process and in this order:

1. `train_step.md`: the training step at the paper's main shapes (6 views x 1024 features,
   state 14, d_model 256, 2 layers, 4 heads, windows of 16, batch 256) on a 20,000-row random
   corpus held on the device, the matched pairs first (PyTorch float32 with TF32 off against JAX
   float32 at XLA's `highest` precision, TF32 against TF32 (`tensorfloat32`), bf16 autocast
   against bf16 matmuls), then the PyTorch twin (`features.model_torch`, the paper's stack) with
   the last layer for the last token alone (`experiments/bench_train.py`'s functions);
2. `epochs_100.md`: 100 epochs of a random corpus of 181,120 training rows (the paper's 181k
   training windows; 15 % more rows held out for validation) through the real training entry
   point (`vfjax.run.fit`: one compiled epoch program, validation and an Orbax checkpoint each
   epoch), early stopping off; the paper: under 3 minutes on an RTX 5090;
3. `sweep.md`: sweeps of S = 10 and then 5 members (seeds and label shapes) as one vmapped epoch
   program against the same members run one after another with one compiled single-member
   program (`experiments/bench_sweep.py`; the median of 3 steady calls each); the target: S = 10
   in at most 2x one run's time;
4. `encoder.md`: the encoder paths of the paper's serving table (per-view batch-1 float32 with
   host copies, all six views batched in float32, TF32 and bf16 autocast), a full tick each with
   the ValueFormer head, DINOv3 ViT-L/16 at 512 px on 480x640 camera images
   (`experiments/bench_serve.py`), random-initialised (timings do not depend on the weights);
5. `serve_tick.md`: the real websocket server on loopback, TF32 and bf16, under K = 1, 2, 4, 8
   concurrent sessions at 2 Hz each: client round trip and the server's own tick.

The time limit: one deadline, `--budget` seconds (default 540) after the start, imports
included. The time left when the first benchmark starts is shared out by SHARES; each benchmark
gets its share plus what the earlier ones left unused, never past the deadline. Within it a
variant (a row, an S, a round of ticks, a K, an epoch) is left out when the time so far plus the
last variant's would pass the allotment, and the table says what was left out (the 100 epochs
then stop after at least two and are projected from the steady ones). A watchdog thread ends
the process (exit 3) `--grace` seconds (default 30) after the deadline, writing `OUT/README.md`
with what finished, so that a hang cannot run on: the default run ends within 570 s of its start
(`faulthandler` ends it 15 s later should the thread not get to run). `OUT/README.md` gathers
the tables; the summary is printed at the end.

Without a CUDA GPU for torch and for JAX it refuses (exit 2), saying how to get CUDA JAX (`make
setup-gpu`). `--toy` runs everything at tiny shapes on whatever device there is (a CPU test
checks the pipeline with it; the figures then mean nothing).

    python experiments/bench_gpu.py --out bench-gpu [--budget 540] [--only train_step,sweep]
"""

from __future__ import annotations

import argparse
import datetime
import faulthandler
import os
import platform
import shlex
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

BENCHMARKS = ("train_step", "epochs_100", "sweep", "encoder", "serve_tick")
# Each benchmark's share of the time left when the first starts.
SHARES = {
    "train_step": 0.15,
    "epochs_100": 0.46,
    "sweep": 0.15,
    "encoder": 0.09,
    "serve_tick": 0.15,
}
PAPER_EPOCHS_S = 180.0  # the paper: 100 epochs in under 3 minutes on an RTX 5090
WATCHDOG_EXIT = 3  # the exit status when the watchdog ends the run
# The pip requirement the `gpu` extra (pyproject.toml) locks: the CUDA plugin of the locked jax.
CUDA_JAX = "jax[cuda12]==0.10.2"


@dataclass(frozen=True)
class Shapes:
    """What each benchmark runs at."""

    name: str
    overrides: tuple[str, ...] = ()  # config overrides of paper-main (the paper's shapes)
    step_rows: int = 20_000  # corpus of the training-step and sweep benchmarks
    step_steps: int = 50  # timed steps per variant of the training step
    epochs: int = 100
    epochs_train_rows: int = 181_120  # 1,132 episodes of 160 samples
    epochs_val_rows: int = 32_000  # 200 episodes, 15 % of the corpus
    sweep_members: tuple[int, ...] = (10, 5)  # in the order run: the key figure (S = 10) first
    sweep_steps: int = 50  # steps per member and epoch
    sweep_repeats: int = 3  # steady calls per side (the median)
    encoder_size: str = "vit-l16"
    resolution: int = 512  # the paper says 518; 512 is this project's (a multiple of 16)
    image: str = "480x640"
    ticks: int = 20
    warmup: int = 5
    sessions: tuple[int, ...] = (1, 2, 4, 8)
    serve_ticks: int = 12
    rate_hz: float = 2.0


PAPER = Shapes("paper")
TOY = Shapes(
    "toy",
    overrides=(
        "model.view_dim=16", "model.d_model=32", "model.n_heads=2", "model.n_layers=1",
        "model.seq_len=4", "train.batch_size=8",
    ),
    step_rows=960, step_steps=2, epochs=3, epochs_train_rows=960, epochs_val_rows=320,
    sweep_members=(2,), sweep_steps=2, sweep_repeats=2, encoder_size="vit-s16", resolution=32,
    image="48x64", ticks=2, warmup=1, sessions=(1, 2), serve_ticks=2, rate_hz=8.0,
)  # fmt: skip


def epochs_split(sh: Shapes, ep_len: int) -> tuple[int, int]:
    """(episodes of the 100 epochs' corpus, how many of them are held out for validation)."""
    n_ep = (sh.epochs_train_rows + sh.epochs_val_rows) // ep_len
    return n_ep, round(n_ep * sh.epochs_val_rows / (sh.epochs_train_rows + sh.epochs_val_rows))


class Guard:
    """A benchmark's allotment of the time: its share, what earlier benchmarks left unused, never
    past the overall deadline. `admit(what)` before each variant: whether the time so far plus
    the last variant's (the time since the previous `admit`) still fits; if not, `what` is noted
    as left out."""

    def __init__(
        self, allot_s: float, share_s: float | None = None, carried_s: float = 0.0,
        clock=time.perf_counter,
    ):  # fmt: skip
        self.allot_s = allot_s
        self.share_s = allot_s if share_s is None else share_s
        self.carried_s, self.clock = carried_s, clock
        self.start = clock()
        self.last_s = 0.0  # the last variant's seconds
        self._began: float | None = None  # when the variant under way began
        self.stopped: list[str] = []  # what was left out for want of time

    def elapsed(self) -> float:
        return self.clock() - self.start

    def fits(self, need_s: float) -> bool:
        """Whether `need_s` more seconds end within the allotment."""
        return self.elapsed() + need_s <= self.allot_s

    def admit(self, what: str) -> bool:
        now = self.clock()
        if self._began is not None:
            self.last_s = now - self._began
        if not self.fits(self.last_s):
            self.skip(what)
            self._began = None
            return False
        self._began = now
        return True

    def skip(self, what: str) -> None:
        self.stopped.append(what)

    def note(self) -> str:
        took = self.elapsed()
        allot = (
            f"{self.allot_s:.0f} s (its share {self.share_s:.0f} s"
            + (f" + {self.carried_s:.0f} s left by earlier benchmarks" if self.carried_s else "")
            + (
                ", cut to the deadline"
                if self.allot_s < self.share_s + self.carried_s - 0.5
                else ""
            )
            + ")"
        )
        if not self.stopped:
            within = "Within" if took <= self.allot_s else "Over (a variant cannot stop midway)"
            return f"{within} its allotment of the budget, {allot}: took {took:.0f} s."
        return (
            f"**Stopped for time**: its allotment of the budget, {allot}, would have been passed "
            f"(it took {took:.0f} s); left out: {', '.join(self.stopped)}."
        )


class Budget:
    """The run's one deadline (`total_s` after it is made) and each benchmark's allotment."""

    def __init__(self, total_s: float, clock=time.perf_counter):
        self.total_s, self.clock = total_s, clock
        self.start = clock()
        self.deadline = self.start + total_s
        self.shares: dict[str, float] = {}
        self.carry = 0.0  # what the benchmarks so far left unused of their allotments

    def left(self) -> float:
        return self.deadline - self.clock()

    def share_out(self, names) -> None:
        """Share the time left among `names` in SHARES' proportions (as the first starts)."""
        left, total = max(0.0, self.left()), sum(SHARES[n] for n in names)
        self.shares = {n: left * SHARES[n] / total for n in names}

    def guard(self, name: str) -> Guard:
        """`name`'s allotment: min(its share + what earlier ones left unused, the time left)."""
        share = self.shares[name]
        allot = max(0.0, min(share + self.carry, self.left()))
        return Guard(allot, share, self.carry, self.clock)

    def close(self, guard: Guard) -> None:
        """A benchmark ended: what it left unused goes to the next."""
        self.carry = max(0.0, guard.allot_s - guard.elapsed())


@dataclass
class Report:
    """One benchmark's markdown: a title, what ran, a table, notes."""

    name: str
    title: str
    lines: list[str] = field(default_factory=list)

    def table(self, header: list[str], rows: list[list[str]]) -> None:
        if not rows:
            rows = [["(none: stopped for time)"] + [""] * (len(header) - 1)]
        self.lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        self.lines += ["| " + " | ".join(r) + " |" for r in rows]
        self.lines.append("")

    def text(self) -> str:
        return f"## {self.title}\n\n" + "\n".join(self.lines).rstrip() + "\n"


class Run:
    """What the run has done (the reports written, the benchmark under way) and its summary,
    `OUT/README.md`; `start_watchdog` ends the process should the deadline pass."""

    def __init__(self, out: Path, budget: Budget, only: list[str], grace_s: float):
        self.out, self.budget, self.only, self.grace_s = out, budget, only, grace_s
        self.reports: list[Report] = []
        self.failed: list[str] = []
        self.not_run: list[str] = []
        self.current: str | None = None
        self.header: list[str] = []
        self.lock = threading.Lock()
        self.timer: threading.Timer | None = None
        self.done = False  # the summary is written: the watchdog has nothing left to do

    def finish(self, r: Report) -> None:
        with self.lock:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / f"{r.name}.md").write_text(r.text())
            self.reports.append(r)
            self.current = None

    def close(self) -> None:
        """Every benchmark has ended: the summary, and the watchdog stood down."""
        with self.lock:
            self.stop_watchdog()
            self.write_summary()
            self.done = True

    def summary(self, note: str = "") -> str:
        took = self.budget.clock() - self.budget.start
        extra = "".join(
            f"; {what}: {', '.join(names)}"
            for what, names in (("failed", self.failed), ("not run for time", self.not_run))
            if names
        )
        return (
            f"# bench-gpu\n\n{took:.0f} s for {len(self.reports)} benchmark(s) (budget "
            f"{self.budget.total_s:.0f} s from the start{extra}). One file per benchmark beside "
            f"this one.\n\n" + (f"{note}\n\n" if note else "")
            + "\n".join(r.text() for r in self.reports)
        )  # fmt: skip

    def write_summary(self, note: str = "") -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "README.md").write_text(self.summary(note))

    def watchdog(self, exit=os._exit) -> None:
        """The deadline and its grace have passed: write what finished and end the process."""
        got = self.lock.acquire(timeout=5)  # a write under way finishes first
        if self.done:  # the run ended while this waited for the lock
            self.lock.release()
            return
        try:
            took = self.budget.clock() - self.budget.start
            done = {r.name for r in self.reports}
            left = [b for b in self.only if b not in done and b != self.current]
            note = (
                f"**Stopped by the watchdog** {took:.0f} s after the start (the deadline, "
                f"{self.budget.total_s:.0f} s, plus {self.grace_s:.0f} s of grace)"
                + (f", during {self.current}" if self.current else "")
                + f"; not run: {', '.join(left) or 'none'}."
            )
            self.out.mkdir(parents=True, exist_ok=True)
            if self.current:
                r = Report(self.current, f"{self.current}: stopped by the watchdog")
                r.lines = [*self.header, note, ""]
                (self.out / f"{self.current}.md").write_text(r.text())
            (self.out / "README.md").write_text(self.summary(note))
            print(f"bench_gpu: {note}", file=sys.stderr, flush=True)
        finally:
            if got:
                self.lock.release()
            exit(WATCHDOG_EXIT)

    def start_watchdog(self, exit=os._exit) -> None:
        at = max(0.0, self.budget.left()) + self.grace_s
        self.timer = threading.Timer(at, self.watchdog, kwargs={"exit": exit})
        self.timer.daemon = True
        self.timer.start()

    def stop_watchdog(self) -> None:
        if self.timer is not None:
            self.timer.cancel()


def fmt(x: float, digits: int = 0) -> str:
    return f"{x:,.{digits}f}"


def device_names() -> tuple[str, str]:
    """(torch's device in words, JAX's devices in words)."""
    import jax
    import torch

    if torch.cuda.is_available():
        tdev = f"cuda: {torch.cuda.get_device_name(0)}"
    else:
        cpu = platform.processor() or platform.machine()
        try:
            for line in Path("/proc/cpuinfo").read_text().splitlines():
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
        except OSError:
            pass
        tdev = f"cpu: {cpu}, torch threads {torch.get_num_threads()}"
    jdev = ", ".join(sorted({f"{d.platform}: {d.device_kind}" for d in jax.devices()}))
    return tdev, f"{jdev} (x{jax.device_count()})"


def release_gpu_memory() -> None:
    """Give torch's cached blocks back between benchmarks (JAX allocates beside it)."""
    import gc

    import torch

    gc.collect()
    if torch.cuda.is_available():
        torch.cuda.empty_cache()


def cuda_missing() -> str | None:
    """Why the GPU benchmarks cannot run here, and what to do (None: a CUDA GPU for torch and
    for JAX)."""
    import torch

    if not torch.cuda.is_available():  # before importing jax: the refusal comes quickly
        return (
            "no CUDA GPU here (torch sees no CUDA device); run it on a machine with one "
            "(`make bench-gpu` installs CUDA JAX there first: `make setup-gpu`), or pass --toy "
            "for tiny shapes on this one"
        )
    import jax

    backend = jax.default_backend()
    if backend == "gpu":
        return None
    env = os.environ.get("JAX_PLATFORMS", "")
    why = f"JAX's backend is {backend}" + (f", JAX_PLATFORMS={env}" if env else "")
    return (
        f"no CUDA GPU for JAX here ({why}) though torch sees one: install CUDA JAX with `make "
        f"setup-gpu` (the `gpu` extra, {CUDA_JAX})"
        + (" and unset JAX_PLATFORMS" if env and "cuda" not in env and "gpu" not in env else "")
        + ", or pass --toy for tiny shapes"
    )


# ------------------------------------------------------------------------------ benchmarks

# The training step's variants in the order run: the matched pairs first, then the rest.
# (name, side, torch mode or JAX model.matmul, TF32 (torch) or matmul precision (JAX))
TRAIN_VARIANTS = (
    ("PyTorch eager float32 (the paper's stack)", "torch", "eager", False),
    ("JAX float32 (`highest`)", "jax", "float32", "float32"),
    ("PyTorch eager TF32", "torch", "eager", True),
    ("JAX TF32 (`tensorfloat32`)", "jax", "float32", "tensorfloat32"),
    ("PyTorch eager bf16 autocast", "torch", "bf16", False),
    ("JAX bf16 matmuls", "jax", "bfloat16", "default"),
    ("PyTorch float32, last layer for the last token", "torch", "eager-last", False),
    ("PyTorch TF32, last layer for the last token", "torch", "eager-last", True),
    ("PyTorch bf16 autocast, last layer for the last token", "torch", "bf16-last", False),
)
# Each JAX variant's PyTorch twin at the same precision.
TRAIN_PAIRS = {
    TRAIN_VARIANTS[1][0]: TRAIN_VARIANTS[0][0],
    TRAIN_VARIANTS[3][0]: TRAIN_VARIANTS[2][0],
    TRAIN_VARIANTS[5][0]: TRAIN_VARIANTS[4][0],
}
TRAIN_HEADER = [
    "variant", "windows/s", "ms/step", "x PyTorch float32", "x PyTorch same precision",
    "TFLOP/s", "first call s",
]  # fmt: skip


def train_step(ctx: Context, guard: Guard) -> Report:
    import jax
    import torch

    from experiments import bench_train as T
    from vfjax.config import override

    sh, B = ctx.shapes, ctx.base.train.batch_size
    r = Report("train_step", "Training step: JAX vs PyTorch, float32 / TF32 / bf16")
    r.lines += [
        f"The vfjax epoch program (sampling, gathering, model, loss and AdamW under one `lax.scan`) "
        f"against the PyTorch twin (the paper's stack) with the same loss and AdamW; "
        f"{sh.step_steps} timed steps of batch {B} per variant (JAX: median of 3 epochs, "
        f"validation subtracted), a {sh.step_rows:,}-row random corpus on the device (JAX: "
        f"float16 features, PyTorch: float32). Run in this order: the matched pairs (PyTorch "
        f"float32 with TF32 off against JAX float32, XLA's `highest` precision; TF32 against JAX's "
        f"`tensorfloat32`; bf16 autocast against `model.matmul=bfloat16`, float32 accumulation), "
        f"then the PyTorch rows with the last layer for the last token. TFLOP/s from XLA's FLOP "
        f"count of one float32 step, counted once (the bf16 step's count is within 1 % of it). "
        f"First call s: PyTorch's first training step; JAX's first call of its epoch program "
        f"({sh.step_steps} steps and a validation pass), compiling included. Baseline: PyTorch eager float32, TF32 off; "
        f"x PyTorch same precision: each JAX row against its pair.",
        "",
    ]
    tdev = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    results: dict[str, tuple[float, float, bool]] = {}  # windows/s, first call s, JAX's
    na: set[str] = set()  # TF32 rows off CUDA
    flops: float | None = None
    base_f32 = override(ctx.base, ["model.matmul=float32"])
    for name, side, mode, prec in TRAIN_VARIANTS:
        torch_tf32_off_cuda = prec is True and tdev.type != "cuda"
        # XLA's CPU backend ignores the precision: it would be float32's program
        jax_tf32_off_gpu = prec == "tensorfloat32" and jax.default_backend() != "gpu"
        if torch_tf32_off_cuda or jax_tf32_off_gpu:
            na.add(name)
            continue
        if not guard.admit(name):
            continue
        if side == "torch":
            step_s, first_s = T.bench_torch(
                base_f32, sh.step_steps, mode, device=tdev, tf32=prec, rows=sh.step_rows
            )
        else:
            cfg = override(ctx.base, [f"model.matmul={mode}"])
            with jax.default_matmul_precision(prec):
                step_s, first_s, data, _, _ = T.bench_jax(cfg, sh.step_steps, rows=sh.step_rows)
            del data
            if flops is None:  # one count for every JAX row: one compile, not three
                flops = T.step_flops(base_f32)
        results[name] = (B / step_s, first_s, side == "jax")
        ctx.log(f"  {name}: {B / step_s:,.0f} windows/s")
    ctx.windows_per_s.update({k: v[0] for k, v in results.items()})
    base = results.get(TRAIN_VARIANTS[0][0], (None,))[0]
    rows = []
    for name, *_ in TRAIN_VARIANTS:
        if name in na:
            rows.append([name, "n/a (CUDA only)", "", "", "", "", ""])
            continue
        if name not in results:
            continue
        wps, first_s, is_jax = results[name]
        pair = results.get(TRAIN_PAIRS.get(name, ""), (None,))[0]
        tflops = f"{flops * wps / B / 1e12:.3g}" if is_jax and flops else ""
        rows.append([
            name, fmt(wps), fmt(1e3 * B / wps, 2), f"{wps / base:.2f}x" if base else "n/a",
            f"{wps / pair:.2f}x" if pair else "", tflops, f"{first_s:.3g}",
        ])  # fmt: skip
    r.table(TRAIN_HEADER, rows)
    jax_best = max((v[0] for k, v in results.items() if v[2]), default=None)
    torch_paper = max(
        (v[0] for k, v in results.items() if not v[2] and "last" not in k), default=None
    )
    torch_any = max((v[0] for k, v in results.items() if not v[2]), default=None)
    if jax_best and torch_paper and torch_any:
        r.lines += [
            f"Fastest JAX / fastest PyTorch as the paper's stack: **{jax_best / torch_paper:.2f}x**; "
            f"/ fastest PyTorch, last-token variants included: {jax_best / torch_any:.2f}x.",
            "",
        ]
    return r


class _OverBudget(Exception):
    pass


def epochs_100(ctx: Context, guard: Guard) -> Report:
    import numpy as np

    from experiments import bench_train as T
    from vfjax.config import override
    from vfjax.data import build_train_data, n_train_rows
    from vfjax.run import fit
    from vfjax.train import HParams, stack_members

    sh = ctx.shapes
    matmul = ctx.matmul
    cfg = override(
        ctx.base,
        [
            f"model.matmul={matmul}",
            f"train.max_epochs={sh.epochs}",
            f"train.patience={sh.epochs}",
            f"train.warmup_epochs={min(ctx.base.train.warmup_epochs, sh.epochs - 1)}",
        ],
    )
    B = cfg.train.batch_size
    r = Report("epochs_100", f"{sh.epochs} epochs end to end (`vfjax.run.fit`)")
    t0 = time.perf_counter()
    c, anns = T.corpus(cfg, sh.epochs_train_rows + sh.epochs_val_rows)
    n_ep, n_val = epochs_split(sh, T.EP_LEN)
    val = list(range(n_ep - n_val, n_ep))
    data, split = build_train_data(c, anns, cfg, n_stages=6, val_episodes=val)
    del c
    n_train = int(n_train_rows(data))
    corpus_s = time.perf_counter() - t0
    steps = -(-n_train // B)
    r.lines += [
        f"A random corpus of {n_train:,} training rows and {n_val * T.EP_LEN:,} validation rows "
        f"({n_ep} episodes of {T.EP_LEN} samples; 6 x {cfg.model.view_dim} float16 features, "
        f"one failure in ten episodes), trained by `vfjax.run.fit`, the function `vf train` "
        f"calls: {sh.epochs} epochs of {steps} steps of batch {B} (one compiled epoch program, "
        f"validation on the held-out rows and an Orbax checkpoint every epoch), "
        f"`model.matmul={matmul}`, early stopping off (`train.patience={sh.epochs}`). "
        f"Building the corpus and putting it on the device took {corpus_s:.1f} s (not in the "
        f"times below). "
        f"Baseline: the paper's {PAPER_EPOCHS_S:.0f} s on an RTX 5090 (not measured here), and "
        f"the same step's rate in the training-step benchmark of this run.",
        "",
    ]
    hp = stack_members([HParams.from_config(cfg)])
    ends: list[float] = []  # when each epoch's line came: after its checkpoint and history

    def log(line: str) -> None:
        ctx.log(f"  {line}")
        if line.startswith("epoch"):
            ends.append(time.perf_counter())
            # Stopped when another epoch like the last would pass the allotment, but not
            # before a steady epoch to project from.
            if len(ends) >= 2 and not guard.fits(ends[-1] - ends[-2]):
                raise _OverBudget

    stopped = False
    with tempfile.TemporaryDirectory(prefix="bench-gpu-epochs-") as tmp:
        t0 = time.perf_counter()
        try:
            fit(cfg, data, split, hp, Path(tmp) / "run", log=log)
        except _OverBudget:
            stopped = True
        wall = time.perf_counter() - t0
        hist = (Path(tmp) / "run" / "history.csv").read_text().splitlines()
    cols = hist[0].split(",")
    rates = [float(row.split(",")[cols.index("windows_per_s")]) for row in hist[1:]]
    done = len(rates)
    windows = steps * B
    epoch_s = [windows / x for x in rates]
    steady = float(np.median(epoch_s[1:])) if done > 1 else epoch_s[0]
    # An epoch's whole wall time (program, fetch, checkpoint, history), from the second on.
    epoch_wall = float(np.median(np.diff(ends))) if len(ends) > 1 else epoch_s[0]
    projected = wall + (sh.epochs - done) * epoch_wall
    if stopped:
        guard.skip(f"epochs {done + 1} to {sh.epochs} (projected from {done} epochs run)")
    ref_name = "JAX bf16 matmuls" if matmul == "bfloat16" else "JAX TF32 (`tensorfloat32`)"
    ref = ctx.windows_per_s.get(ref_name)
    total = wall if not stopped else projected
    rows = [
        ["epochs run", f"{done} of {sh.epochs}" + (" (stopped for time)" if stopped else "")],
        ["wall time of `fit`", f"{wall:.1f} s"],
        ["first epoch (compile and run, validation included)", f"{epoch_s[0]:.1f} s"],
        [
            "steady epoch program, validation included (median)",
            f"{steady:.2f} s, {windows / steady:,.0f} windows/s",
        ],
        ["steady epoch wall time, checkpoint included (median)", f"{epoch_wall:.2f} s"],
        [f"{sh.epochs} epochs" + (" (projected)" if stopped else ""), f"{total:.1f} s"],
        [f"the paper's {PAPER_EPOCHS_S:.0f} s (RTX 5090) / this", f"{PAPER_EPOCHS_S / total:.2f}x"],
        [
            "steady epoch rate (validation included) / the training-step rate (validation "
            "subtracted)",
            f"{windows / steady / ref:.2f} (against {ref_name}: {ref:,.0f} windows/s)"
            if ref
            else "n/a (training-step benchmark not run)",
        ],
    ]
    r.table(["figure", "value"], rows)
    r.lines += [
        "The wall time includes the first epoch's compile, validation and checkpointing each "
        "epoch; a projection adds the epochs left at the steady epoch wall time. The epoch "
        f"program's rate counts its validation pass over the {n_val * T.EP_LEN:,} held-out rows "
        "(the training-step benchmark subtracts it), so that ratio is below 1 by validation's "
        "share of an epoch.",
        "",
    ]
    return r


def sweep(ctx: Context, guard: Guard) -> Report:
    from experiments import bench_sweep as W
    from experiments import bench_train as T
    from vfjax.config import override
    from vfjax.data import build_train_data
    from vfjax.train import make_train, stack_members

    sh = ctx.shapes
    cfg = override(ctx.base, [f"model.matmul={ctx.matmul}"])
    B = cfg.train.batch_size
    c, anns = T.corpus(cfg, sh.step_rows)
    data, _ = build_train_data(c, anns, cfg, n_stages=6, val_episodes=[0])
    del c
    trainer = make_train(cfg, data, sh.sweep_steps * B)
    order = sorted(sh.sweep_members, reverse=True)  # the largest (S = 10, the target's) first
    r = Report("sweep", "Sweeps: S members vmapped vs one after another")
    r.lines += [
        f"S members (seeds 0..S-1, the five label shapes in turn) as one vmapped epoch program "
        f"(`train.members=vmap`) against the same members one after another with one compiled "
        f"single-member program (a sequential sweep that compiles once); {sh.sweep_steps} steps "
        f"of batch {B} per member and epoch, `model.matmul={ctx.matmul}`, a {sh.step_rows:,}-row "
        f"random corpus on the device; steady state: the median of {sh.sweep_repeats} calls "
        f"after the first, each side. Run in the order S = {', '.join(map(str, order))} (the "
        f"target's S first). One run (the baseline, S = 1): the first member's epoch alone. "
        f"Target: S = 10 vmapped in at most 2x one run's time.",
        "",
    ]
    hps = W.sweep_members(cfg, order[0])
    guard.admit("one run and the sequential members")  # the baseline: always run
    seq, seq_first = W.timed_sequential(trainer, hps, data, repeats=sh.sweep_repeats)
    one = seq[0]
    ctx.log(f"  one run: {one:.3f} s per epoch")
    w1 = sh.sweep_steps * B
    by_s = {
        1: [
            "1 (one run: the baseline)", f"{one:.3f} s ({w1 / one:,.0f} windows/s)",
            f"{one:.3f} s ({w1 / one:,.0f} windows/s)", "1.00x", "1.00x", f"{seq_first:.1f} s",
        ]
    }  # fmt: skip
    for S in order:
        if not guard.admit(f"S = {S}"):
            continue
        vm_s, vm_first = W.timed_epoch(
            trainer, stack_members(hps[:S]), data, "vmap", repeats=sh.sweep_repeats
        )
        seq_s = sum(seq[:S])
        windows = S * w1
        target = " (target <= 2x)" if S == 10 else ""
        by_s[S] = [
            str(S), f"{vm_s:.3f} s ({windows / vm_s:,.0f} windows/s)",
            f"{seq_s:.3f} s ({windows / seq_s:,.0f} windows/s)", f"{seq_s / vm_s:.2f}x",
            f"**{vm_s / one:.2f}x**{target}", f"{vm_first:.1f} s",
        ]  # fmt: skip
        ctx.log(f"  S={S}: vmapped {vm_s:.3f} s, sequential {seq_s:.3f} s")
    r.table(
        ["S", "vmapped epoch", "sequential epochs", "sequential / vmapped",
         "vmapped / one run", "vmapped first call"],
        [by_s[S] for S in sorted(by_s)],
    )  # fmt: skip
    r.lines += [
        f"The sequential members' first call (compile and run, once for all): {seq_first:.1f} s.",
        "",
    ]
    return r


def _serve_bench(ctx: Context):
    if ctx.serve is None:
        import torch

        from experiments import bench_serve as V

        sh = ctx.shapes
        argv = [
            "--size", sh.encoder_size, "--resolution", str(sh.resolution), "--image", sh.image,
            "--ticks", str(sh.ticks), "--warmup", str(sh.warmup), "--rate-hz", str(sh.rate_hz),
            "--sessions", ",".join(map(str, sh.sessions)),
            "--threads", str(max(1, torch.get_num_threads()) if sh.name == "paper" else 1),
        ]  # fmt: skip
        ctx.serve = V.Bench(V.parser().parse_args(argv), ctx.base_overrides)
    return ctx.serve


def encoder(ctx: Context, guard: Guard) -> Report:
    import numpy as np

    sh = ctx.shapes
    b = _serve_bench(ctx)
    marks: list[float] = []

    def keep_going() -> bool:  # before each round of ticks after the first timed one
        now = guard.elapsed()
        # the last round's time; at the first ask, the warm-up's and one timed round's average
        last = (now - marks[-1]) / (1 if len(marks) > 1 else b.args.warmup + 1)
        marks.append(now)
        return guard.fits(last)

    marks.append(guard.elapsed())
    rows_in = b.tick_rows(keep_going)
    if b.timed_ticks < sh.ticks:
        guard.skip(f"ticks {b.timed_ticks + 1} to {sh.ticks} of every path")
    ref = float(np.median(rows_in[0][1]))
    ctx.tick_ref_ms = ref
    n_views = len(b.frames_np[0]) * 2  # every camera whole and an ROI of it
    px = f"{sh.resolution} px" + (
        " (the paper says 518 px; 512, a multiple of the 16-px patch, is this project's choice)"
        if sh.name == "paper"
        else ""
    )
    r = Report("encoder", "Serving table: encoder paths, one tick each")
    r.lines += [
        f"One tick: six views (three {sh.image} cameras and a gripper ROI of each) cropped, resized "
        f"and encoded by DINOv3 {sh.encoder_size} at {px}, **random-initialised** "
        f"(transformers' own classes from the config; no weights downloaded: timings do not "
        f"depend on them), then the ValueFormer head over a {b.cfg.seq_len}-sample window; "
        f"{b.timed_ticks} ticks after {sh.warmup} warm-up, the variants interleaved. Baseline: "
        f"the per-view batch-1 float32 path with host copies. max abs dF and dV: the largest "
        f"change of the features and of V_mc / p_fail against it. Paper (RTX 5090, ViT-L/16): "
        f"2.0x batched, 4.1x bf16.",
        "",
    ]
    rows = []
    for name, ms, df, dv in rows_in:
        if ms is None:
            rows.append([name, "n/a (CUDA only)", "", "", "", "", "", ""])
            continue
        p50 = float(np.median(ms))
        rows.append([
            name, fmt(ms.mean(), 1), fmt(p50, 1), fmt(np.percentile(ms, 90), 1),
            f"{ref / p50:.2f}x", fmt(1e3 * n_views / p50, 1), f"{df:.1e}", f"{dv:.1e}",
        ])  # fmt: skip
    r.table(
        ["path", "mean ms", "p50 ms", "p90 ms", "x per-view (p50)", "images/s", "max abs dF",
         "max abs dV"],
        rows,
    )  # fmt: skip
    return r


def serve_tick(ctx: Context, guard: Guard) -> Report:
    import numpy as np

    sh = ctx.shapes
    b = _serve_bench(ctx)
    b.args.ticks, b.args.warmup = sh.serve_ticks, min(sh.warmup, 2)
    seconds_per_k = (b.args.ticks + b.args.warmup) / sh.rate_hz
    marks: list[float] = []

    def keep_going() -> bool:  # before each K: the last K's time (at least a K's ticks) must fit
        now = guard.elapsed()
        last = max(seconds_per_k, now - marks[-1]) if marks else seconds_per_k
        marks.append(now)
        return guard.fits(last)

    loads = b.load_rows(list(sh.sessions), keep_going)
    for compute in ("TF32" if b.dev.type == "cuda" else "float32", "bf16"):
        for k in sh.sessions:
            if (compute, k) not in loads:
                guard.skip(f"{compute} K = {k}")
    ref = ctx.tick_ref_ms
    r = Report("serve_tick", "Serving tick under K sessions (the real server)")
    r.lines += [
        f"The websocket server (`features.serve.CriticServer`) on loopback with an export of the "
        f"same head and encoder (DINOv3 {sh.encoder_size} at {sh.resolution} px, random-"
        f"initialised), encoding in {'TF32' if b.dev.type == 'cuda' else 'float32'} and then "
        f"bf16; K client threads each ticking at {sh.rate_hz:g} Hz, {sh.serve_ticks} ticks "
        f"after {b.args.warmup} warm-up per session. Duty: the share of the wall time the server "
        f"spends in ticks (K x rate x mean tick); late: ticks a client could not send on time. "
        f"Baseline: the per-view batch-1 float32 tick of the encoder benchmark"
        + (f" ({fmt(ref, 1)} ms p50)." if ref else " (not run)."),
        "",
    ]
    rows = []
    for (compute, k), (rt, sv, late) in loads.items():
        p50 = float(np.median(rt))
        duty = k * sh.rate_hz * sv.mean() / 1e3
        rows.append([
            compute, str(k), fmt(p50, 1), fmt(np.percentile(rt, 90), 1),
            fmt(np.median(sv), 1), fmt(np.percentile(sv, 90), 1), f"{100 * duty:.0f} %",
            str(late), f"{ref / p50:.2f}x" if ref else "n/a",
        ])  # fmt: skip
    r.table(
        ["compute", "K sessions", "round trip p50 ms", "p90 ms", "server tick p50 ms", "p90 ms",
         "duty", "late", "x per-view tick (p50)"],
        rows,
    )  # fmt: skip
    return r


RUNNERS = {
    "train_step": train_step,
    "epochs_100": epochs_100,
    "sweep": sweep,
    "encoder": encoder,
    "serve_tick": serve_tick,
}


@dataclass
class Context:
    shapes: Shapes
    base: object  # the paper-main Config with the shapes' overrides
    base_overrides: tuple[str, ...]
    matmul: str
    log: object = print
    windows_per_s: dict = field(default_factory=dict)  # the training step's, for later ratios
    tick_ref_ms: float | None = None
    serve: object = None


def make_context(toy: bool, matmul: str, log=print) -> Context:
    """The benchmarks' context at the paper's shapes (or the toy ones)."""
    from vfjax.config import get_config, override

    shapes = TOY if toy else PAPER
    base = override(get_config("paper-main"), list(shapes.overrides))
    return Context(shapes, base, shapes.overrides, matmul, log)


def parse(argv=None):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--out", type=Path, default=Path("bench-gpu"), help="folder of the tables")
    p.add_argument(
        "--toy", action="store_true", help="tiny shapes on whatever device there is (a test)"
    )
    p.add_argument(
        "--budget",
        type=float,
        default=None,
        help="seconds from the start to the deadline, imports included (default 540; with "
        "--toy 1800, so that a slow CPU does not cut the toy run)",
    )
    p.add_argument(
        "--grace",
        type=float,
        default=30.0,
        help="seconds after the deadline at which the watchdog ends the run (default 30)",
    )
    p.add_argument(
        "--only", default=",".join(BENCHMARKS), help=f"comma-separated of {', '.join(BENCHMARKS)}"
    )
    p.add_argument(
        "--matmul",
        default="bfloat16",
        choices=("float32", "bfloat16"),
        help="model.matmul of the 100 epochs and the sweep",
    )
    return p.parse_args(argv)


def pick(only: str) -> tuple[list[str], list[str]]:
    """(the benchmarks `--only` names, in the canonical order whatever its own; unknown names)."""
    wanted = {b.strip() for b in only.split(",") if b.strip()}
    return [b for b in BENCHMARKS if b in wanted], sorted(wanted - set(BENCHMARKS))


def main(argv=None) -> int:
    args = parse(argv)
    if args.budget is None:
        args.budget = 1800.0 if args.toy else 540.0
    budget = Budget(args.budget)  # the one deadline: from here, imports included
    # JAX and torch share the GPU in this process: JAX takes memory as it needs it instead of
    # 75 % of the device at its start (set before JAX is first imported; an explicit setting of
    # the caller's is kept).
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    only, unknown = pick(args.only)
    if unknown:
        print(f"bench_gpu: unknown benchmark(s) {', '.join(unknown)}", file=sys.stderr)
        return 2
    run = Run(args.out, budget, only, args.grace)
    run.start_watchdog()
    # The last resort, should the watchdog thread not get to run (a call holding the GIL).
    faulthandler.dump_traceback_later(max(0.0, budget.left()) + args.grace + 15, exit=True)
    try:
        return _main(args, budget, run, only, argv)
    finally:
        run.stop_watchdog()
        faulthandler.cancel_dump_traceback_later()


def _main(args, budget: Budget, run: Run, only: list[str], argv) -> int:
    if not args.toy and (why := cuda_missing()):
        print(f"bench_gpu: {why}", file=sys.stderr)
        return 2
    if args.toy:  # one torch thread: on a small shared CPU two OpenMP threads stall each other
        import torch

        torch.set_num_threads(1)
    ctx = make_context(args.toy, args.matmul)
    shapes, base = ctx.shapes, ctx.base
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    tdev, jdev = device_names()
    cmd = "python experiments/bench_gpu.py " + " ".join(
        shlex.quote(a) for a in (sys.argv[1:] if argv is None else argv)
    )
    m = base.model
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    run.header = [
        f"Command: `{cmd.strip()}` ({when}). Shapes: {shapes.name}"
        + (" (**toy: the figures mean nothing**)" if args.toy else "")
        + f": {m.n_views} views x {m.view_dim}, state {m.state_dim}, d_model {m.d_model}, "
        f"{m.n_layers} layers, {m.n_heads} heads, seq_len {m.seq_len}, batch "
        f"{base.train.batch_size}.",
        "",
        f"Devices: torch {tdev}; JAX {jdev}.",
        "",
    ]
    print(
        f"bench_gpu: {shapes.name} shapes; torch {tdev}; JAX {jdev}; budget {args.budget:.0f} s "
        f"({budget.left():.0f} s left)"
    )
    budget.share_out(only)
    for name in only:
        guard = budget.guard(name)
        run.current = name
        if guard.allot_s <= 0:
            run.not_run.append(name)
            r = Report(name, f"{name}: not run")
            r.lines += [f"**Not run**: the deadline ({args.budget:.0f} s) had passed.", ""]
        else:
            print(f"[{name}] (allotted {guard.allot_s:.0f} s)", flush=True)
            try:
                r = RUNNERS[name](ctx, guard)
                r.lines += [guard.note(), ""]
            except Exception as e:  # an unattended run goes on to the next benchmark
                import traceback

                traceback.print_exc()
                run.failed.append(name)
                r = Report(name, name)
                r.lines += [
                    f"**Failed** after {guard.elapsed():.0f} s: `{type(e).__name__}: {e}`",
                    "",
                ]
        budget.close(guard)
        r.lines = run.header + r.lines
        release_gpu_memory()
        run.finish(r)
        print(r.text(), flush=True)
    run.close()
    took = budget.clock() - budget.start
    print(f"bench_gpu: {took:.0f} s in all; tables in {out}/ ({', '.join(only)})")
    return 1 if run.failed else 0


if __name__ == "__main__":
    sys.exit(main())
