"""`make bench-gpu` (experiments/bench_gpu.py): its whole pipeline at toy shapes on the CPU, its
refusal without CUDA (torch's or JAX's), the paper's shapes it runs at, and the time limit's
arithmetic (the deadline, the allotments, the skips, the watchdog) on a fake clock. No timing of
real work is asserted: only that every table is written, with its header, its baseline row at
1.00x and finite positive figures."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import threading
import tomllib
from pathlib import Path

import pytest

from experiments import bench_gpu as G

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "experiments" / "bench_gpu.py"
# Each table's header row, and the columns whose cells must hold a finite positive number.
TABLES = {
    "train_step": (G.TRAIN_HEADER, ["windows/s", "ms/step", "x PyTorch float32", "first call s"]),
    "epochs_100": (["figure", "value"], ["value"]),
    "sweep": (
        [
            "S",
            "vmapped epoch",
            "sequential epochs",
            "sequential / vmapped",
            "vmapped / one run",
            "vmapped first call",
        ],
        ["vmapped epoch", "sequential epochs", "sequential / vmapped", "vmapped / one run"],
    ),
    "encoder": (
        [
            "path",
            "mean ms",
            "p50 ms",
            "p90 ms",
            "x per-view (p50)",
            "images/s",
            "max abs dF",
            "max abs dV",
        ],
        ["mean ms", "p50 ms", "p90 ms", "x per-view (p50)", "images/s"],
    ),
    "serve_tick": (
        [
            "compute",
            "K sessions",
            "round trip p50 ms",
            "p90 ms",
            "server tick p50 ms",
            "p90 ms",
            "duty",
            "late",
            "x per-view tick (p50)",
        ],
        ["round trip p50 ms", "server tick p50 ms", "x per-view tick (p50)"],
    ),
}


def env(**extra) -> dict:
    e = {**os.environ, "JAX_PLATFORMS": "cpu", "CUDA_VISIBLE_DEVICES": "", **extra}
    e.setdefault("HF_HUB_OFFLINE", "1")
    e.setdefault("TRANSFORMERS_OFFLINE", "1")
    return e


def first_number(cell: str) -> float | None:
    m = re.search(r"-?[\d,]*\.?\d+(?:e[-+]?\d+)?", cell.replace("**", ""))
    return float(m.group().replace(",", "")) if m else None


def table_of(text: str) -> tuple[list[str], list[list[str]]]:
    """The first markdown table of `text`: (header, rows)."""
    lines = [ln for ln in text.splitlines() if ln.startswith("|")]
    cells = [[c.strip() for c in ln.strip("|").split("|")] for ln in lines]
    assert len(cells) >= 3, text
    assert set(lines[1]) <= set("|-"), lines[1]
    return cells[0], cells[2:]


def column(header: list[str], rows: list[list[str]], name: str) -> list[str]:
    return [r[header.index(name)] for r in rows]


def toy_run_in_process(out: Path, only: str, monkeypatch) -> str:
    """`bench_gpu.py --toy --out OUT --only ONLY` in this process (its `main`): what it printed.
    torch sees no CUDA, as the subprocess's CUDA_VISIBLE_DEVICES= makes it; the toy run sets torch
    to one thread, which is undone after it."""
    import contextlib
    import io

    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    threads = torch.get_num_threads()
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):
            code = G.main(["--toy", "--out", str(out), "--only", only])
    finally:
        torch.set_num_threads(threads)
    assert code == 0, printed.getvalue()[-3000:]
    return printed.getvalue()


def check_tables(out: Path, stdout: str, names: list[str]) -> None:
    """The tables of a toy run of the benchmarks `names`: each written, in the combined file, with
    its header, its baseline at 1.00x and finite positive figures."""
    assert "tables in" in stdout
    readme = (out / "README.md").read_text()
    assert "watchdog" not in readme and "not run" not in readme, readme[:2000]
    texts = {name: (out / f"{name}.md").read_text() for name in names}
    assert not {f"{b}.md" for b in G.BENCHMARKS if b not in names} & {p.name for p in out.iterdir()}
    for name in names:
        header, numeric = TABLES[name]
        text = texts[name]
        assert "Command: `python experiments/bench_gpu.py --toy" in text, name
        assert "Devices: torch " in text, name
        assert "Failed" not in text and "Stopped" not in text, text
        got_header, rows = table_of(text)
        assert got_header == header, (name, got_header)
        assert rows, name
        assert text.split("\n", 1)[0] in readme, name  # the combined file holds every table
        for row in rows:
            assert len(row) == len(header), (name, row)
            if "n/a" in " ".join(row):  # a TF32 row off CUDA
                continue
            for col in numeric:
                x = first_number(row[header.index(col)])
                assert x is not None and math.isfinite(x) and x > 0, (name, col, row)

    if "train_step" in names:
        # The training step: every variant in the order run (the matched pairs first), the
        # baseline at 1.00x, JAX float32 against its pair (the baseline itself) alike in both
        # ratio columns.
        header, rows = table_of(texts["train_step"])
        assert [r[0] for r in rows] == [v[0] for v in G.TRAIN_VARIANTS]
        assert column(header, rows, "x PyTorch float32")[0] == "1.00x"
        jax_f32 = rows[1]
        assert jax_f32[0] == "JAX float32 (`highest`)"
        assert jax_f32[header.index("x PyTorch same precision")] == jax_f32[3]
        assert first_number(jax_f32[header.index("TFLOP/s")]) > 0
        assert "JAX's first call of its epoch program" in texts["train_step"]
    if "sweep" in names:
        # The sweep: the one run (the baseline) at 1.00x, then each S of the toy shapes.
        header, rows = table_of(texts["sweep"])
        assert column(header, rows, "S") == ["1 (one run: the baseline)", "2"]
        assert column(header, rows, "vmapped / one run")[0] == "1.00x"
        assert "the median of 2 calls" in texts["sweep"]
    if "encoder" in names:
        # The encoder: every path but TF32 (CUDA only), the per-view baseline at 1.00x, every
        # tick.
        header, rows = table_of(texts["encoder"])
        assert [r[1] == "n/a (CUDA only)" for r in rows] == [False, False, True, False]
        assert column(header, rows, "x per-view (p50)")[0] == "1.00x"
        assert "random-initialised" in texts["encoder"]
        assert f"{G.TOY.ticks} ticks after" in texts["encoder"]
        if "serve_tick" in names:  # the server's baseline is the encoder table's per-view tick
            p50 = column(header, rows, "p50 ms")[0]
            assert f"({p50} ms p50)" in texts["serve_tick"], texts["serve_tick"]
    if "epochs_100" in names:
        epochs = dict(table_of(texts["epochs_100"])[1])
        assert epochs["epochs run"].startswith("3 of 3"), epochs
        assert "validation included" in texts["epochs_100"]


@pytest.mark.slow
@pytest.mark.long
@pytest.mark.torch
def test_toy_run_writes_every_table_with_positive_finite_figures(tmp_path):
    """The whole toy run as `make bench-gpu` runs it: its own process, every benchmark."""
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--toy", "--out", str(tmp_path)],
        cwd=ROOT, env=env(), capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    check_tables(tmp_path, proc.stdout, list(G.BENCHMARKS))


@pytest.mark.slow
@pytest.mark.torch
def test_toy_serving_benchmarks_write_their_tables_in_process(tmp_path, monkeypatch):
    """The short form of the toy run: the serving benchmarks (the encoder's paths, then the real
    server, whose baseline is the encoder table's tick) through `main`, `--only` and the combined
    file, in this process. The training benchmarks' tables (JAX epoch programs to trace, most of
    the whole run's time) are the long form's; `vfjax.run.fit` through `epochs_100` is also run
    by test_a_spent_allotment_stops_the_epochs_and_says_so."""
    pytest.importorskip("torch")
    stdout = toy_run_in_process(tmp_path, "encoder,serve_tick", monkeypatch)
    check_tables(tmp_path, stdout, ["encoder", "serve_tick"])


@pytest.mark.torch
def test_refuses_without_cuda_in_one_line():
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--out", "unused"],
        cwd=ROOT, env=env(), capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no CUDA GPU here" in lines[0] and "--toy" in lines[0], lines
    assert "make setup-gpu" in lines[0], lines
    assert not (ROOT / "unused").exists()


@pytest.mark.torch
def test_torch_with_cuda_but_cpu_jax_says_how_to_get_cuda_jax(monkeypatch):
    torch = pytest.importorskip("torch")
    jax = pytest.importorskip("jax")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    monkeypatch.delenv("JAX_PLATFORMS", raising=False)
    why = G.cuda_missing()
    assert why is not None and "JAX's backend is cpu" in why and "torch sees one" in why
    assert "make setup-gpu" in why and G.CUDA_JAX in why and "--toy" in why
    assert "JAX_PLATFORMS" not in why
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")  # CUDA JAX present but turned off
    assert "unset JAX_PLATFORMS" in G.cuda_missing()
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert G.cuda_missing() is None


def test_cuda_jax_is_the_gpu_extra_at_the_locked_jax_and_only_setup_gpu_installs_it():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert G.CUDA_JAX in project["optional-dependencies"]["gpu"]
    lock = (ROOT / "uv.lock").read_text()
    locked_jax = re.search(r'^name = "jax"\nversion = "([^"]+)"', lock, re.M)[1]
    assert G.CUDA_JAX == f"jax[cuda12]=={locked_jax}"
    assert re.search(
        r'^name = "jax-cuda12-plugin"\nversion = "' + re.escape(locked_jax), lock, re.M
    )
    make = (ROOT / "Makefile").read_text()
    syncs = re.findall(r"^\t\$\(UV\) sync (.*)$", make, re.M)
    assert "--frozen --compile-bytecode --all-extras --no-extra gpu" in syncs  # no CUDA JAX
    setup_gpu = re.search(r"^setup-gpu: \$\(STAMP\)\n((?:\t.*\n)+)", make, re.M)[1]
    assert "\t$(UV) sync --frozen --compile-bytecode --all-extras\n" in setup_gpu, setup_gpu
    assert re.search(r"^bench-gpu: setup-gpu$", make, re.M)


def test_the_paper_shapes_are_the_papers():
    ctx = G.make_context(False, "bfloat16")
    m, sh = ctx.base.model, ctx.shapes
    assert sh is G.PAPER and not sh.overrides
    assert (m.n_views, m.view_dim, m.state_dim) == (6, 1024, 14)
    assert (m.d_model, m.n_layers, m.n_heads, m.seq_len) == (256, 2, 4, 16)
    assert ctx.base.train.batch_size == 256
    # ViT-L/16 (CLS width 1024, the head's view_dim) at 512 px: the paper's 518 rounded to a
    # multiple of the 16-px patch, on 480x640 cameras.
    assert (sh.encoder_size, sh.resolution, sh.image) == ("vit-l16", 512, "480x640")
    assert sh.resolution % 16 == 0 and abs(sh.resolution - 518) < 16
    # The 100 epochs: the paper's 181k training windows (episodes of 160), 15 % held out.
    n_ep, n_val = G.epochs_split(sh, 160)
    assert ((n_ep - n_val) * 160, n_val * 160) == (181_120, 32_000)
    assert sh.epochs == 100
    assert sh.sweep_members[0] == 10 and sorted(sh.sweep_members) == [5, 10]  # S = 10 first
    assert sh.sweep_repeats == 3
    assert sh.sessions == (1, 2, 4, 8) and sh.rate_hz == 2.0


def test_only_keeps_the_canonical_order():
    assert G.pick("serve_tick, sweep,train_step") == (["train_step", "sweep", "serve_tick"], [])
    assert G.pick("sweep,nope") == (["sweep"], ["nope"])
    assert G.pick(",".join(G.BENCHMARKS))[0] == list(G.BENCHMARKS)


class Clock:
    """A clock that moves only when told."""

    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_each_benchmark_gets_its_share_plus_what_was_left_never_past_the_deadline():
    clock = Clock()
    budget = G.Budget(110.0, clock)
    clock.t = 10.0  # start-up counts: 100 s left when the benchmarks start
    budget.share_out(list(G.BENCHMARKS))
    assert sum(budget.shares.values()) == pytest.approx(100.0)
    assert budget.shares["epochs_100"] == pytest.approx(46.0)
    g = budget.guard("train_step")
    assert g.allot_s == pytest.approx(15.0)
    clock.t += 5.0  # done in 5 s: 10 s left over
    budget.close(g)
    g = budget.guard("epochs_100")
    assert g.allot_s == pytest.approx(46.0 + 10.0) and g.carried_s == pytest.approx(10.0)
    assert "left by earlier benchmarks" in g.note()
    clock.t += 90.0  # it overran: nothing carried, and only 5 s left to the deadline
    budget.close(g)
    assert "Over" in g.note()
    g = budget.guard("sweep")
    assert g.allot_s == pytest.approx(5.0) and "cut to the deadline" in g.note()
    clock.t += 6.0
    budget.close(g)
    assert budget.guard("encoder").allot_s == 0.0  # past the deadline: not run


def test_a_variant_is_left_out_when_the_last_ones_time_would_pass_the_allotment():
    clock = Clock()
    g = G.Guard(10.0, clock=clock)
    assert g.admit("a")  # nothing measured yet: the first always starts
    clock.t = 4.0
    assert g.admit("b") and g.last_s == pytest.approx(4.0)  # 4 s so far + a's 4 s <= 10
    clock.t = 8.0
    assert not g.admit("c")  # 8 s so far + b's 4 s > 10
    clock.t = 8.5
    assert not g.admit("d") and g.last_s == pytest.approx(4.0)  # nothing ran since
    assert g.stopped == ["c", "d"]
    assert g.fits(1.5) and not g.fits(2.0)
    note = g.note()
    assert note.startswith("**Stopped for time**") and "left out: c, d." in note, note


def test_the_watchdog_writes_what_finished_and_ends_the_run(tmp_path):
    run = G.Run(tmp_path, G.Budget(0.0), list(G.BENCHMARKS), grace_s=0.0)
    run.header = ["Command: `test`.", ""]
    done = G.Report("train_step", "Training step")
    done.table(["variant", "windows/s"], [["x", "1"]])
    run.finish(done)
    run.current = "epochs_100"
    codes, fired = [], threading.Event()

    def exit(code):  # instead of os._exit
        codes.append(code)
        fired.set()

    run.start_watchdog(exit=exit)  # the deadline has passed: it fires at once
    assert fired.wait(10)
    assert codes == [G.WATCHDOG_EXIT]
    readme = (tmp_path / "README.md").read_text()
    assert "**Stopped by the watchdog**" in readme and "during epochs_100" in readme
    assert "not run: sweep, encoder, serve_tick." in readme
    assert "## Training step" in readme and "| x | 1 |" in readme  # what finished
    stopped = (tmp_path / "epochs_100.md").read_text()
    assert "Command: `test`." in stopped and "**Stopped by the watchdog**" in stopped


@pytest.mark.slow
@pytest.mark.torch
def test_a_spent_allotment_stops_the_epochs_and_says_so():
    pytest.importorskip("torch")
    ctx = G.make_context(True, "bfloat16", log=lambda *_: None)
    guard = G.Guard(0.0)  # spent from the start: two epochs (one steady) and no more
    r = G.epochs_100(ctx, guard)
    assert guard.stopped and guard.stopped[0].startswith("epochs 3 to 3"), guard.stopped
    rows = dict(table_of(r.text())[1])
    assert rows["epochs run"] == "2 of 3 (stopped for time)", rows
    projected = first_number(rows["3 epochs (projected)"])
    assert projected is not None and math.isfinite(projected) and projected > 0, rows
    assert guard.note().startswith("**Stopped for time**")
