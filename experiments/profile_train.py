"""Where the training step's time goes: XLA's own profile of the epoch program, per operation.

Traces one epoch of the vfjax training program at the paper's main shapes (the corpus and
shapes of `bench_train.py`) with `jax.profiler`, reads the trace XLA's CPU runtime wrote (one
event per executed HLO thunk, on each thread of its pool) with `jax.profiler.ProfileData`, and
attributes each event's exclusive time to the operation of the training step it ran for (an
operation inside a fusion, a loop or a call is charged to the step-level operation that holds
it; validation, which the epoch runs after its steps, is left out). Each step-level operation
is named by the source its HLO metadata records (`ValueFormer/layers_0/linear1`, forward or
backward) or, where the metadata is gone (XLA's YNNPACK dot fusions), by its shapes.

Prints the time per step by part of the model and the costliest operations, in thread-ms (each
operation's wall time on the thread that ran it, added over the pool's threads: an operation
that splits its work over the pool counts once; two independent ones run at the same time both
count, so the total can pass the step's wall time). With `--torch`, the PyTorch twin's step in
the same precision under `torch.profiler` (self CPU time per aten operator, the matmuls' share).
Run: `python experiments/profile_train.py [--matmul auto] [--steps 4] [--top 30] [--torch]`.
"""

from __future__ import annotations

import argparse
import collections
import glob
import re
import tempfile
import time
from dataclasses import dataclass

import jax

from experiments.bench_train import corpus
from vfjax.config import get_config, override
from vfjax.data import build_train_data
from vfjax.train import HParams, make_train

_INSTR = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = (.*)$")
_COMP = re.compile(r"^(?:ENTRY )?%([\w.\-]+) .*\{$")
_CALLS = re.compile(r"(?:calls|body|condition|to_apply|branch_computations)=\{?%?([\w.\-, %]+)\}?")
_OP_NAME = re.compile(r'op_name="([^"]*)"')


@dataclass(frozen=True)
class Hlo:
    """The optimized module's instructions: where each one is, what it calls, its metadata."""

    comp_of: dict[str, str]  # instruction -> the computation holding it
    caller: dict[str, str]  # computation -> the instruction that calls it
    calls: dict[str, list[str]]  # instruction -> the computations it calls
    body: dict[str, list[str]]  # computation -> its instructions
    text: dict[str, str]  # instruction -> its line (after "name = ")
    entry: str


def parse_hlo(txt: str) -> Hlo:
    comp_of, caller, calls, body, text, entry, comp = {}, {}, {}, {}, {}, "", None
    for line in txt.splitlines():
        m = _COMP.match(line)
        if m and not line.startswith(" "):
            comp = m.group(1)
            body[comp] = []
            if line.startswith("ENTRY"):
                entry = comp
            continue
        m = _INSTR.match(line)
        if m and comp is not None:
            name, rest = m.groups()
            comp_of[name], text[name] = comp, rest
            body[comp].append(name)
            called = []
            for group in _CALLS.findall(rest):
                called += [c.strip().lstrip("%") for c in group.split(",") if c.strip()]
            calls[name] = called
            for c in called:
                caller[c] = name
    return Hlo(comp_of, caller, calls, body, text, entry)


def training_body(hlo: Hlo) -> str:
    """The body of the epoch's training loop: of the entry's while loops, the one holding the most
    instructions (validation's scan holds the forward alone)."""

    def size(comp, seen):
        n = 0
        for i in hlo.body.get(comp, []):
            n += 1
            for c in hlo.calls[i]:
                if c not in seen:
                    seen.add(c)
                    n += size(c, seen)
        return n

    whiles = [i for i in hlo.body[hlo.entry] if " while(" in hlo.text[i]]
    best = max(whiles, key=lambda w: size(_body_of(hlo, w), set()))
    return _body_of(hlo, best)


def _body_of(hlo: Hlo, instr: str) -> str:
    return re.search(r"body=%?([\w.\-]+)", hlo.text[instr]).group(1)


def step_op(hlo: Hlo, instr: str, body: str) -> str | None:
    """The training step's operation that `instr` runs for (itself, or the fusion, loop or call of
    the step that holds it); None outside the training loop."""
    while instr in hlo.comp_of:
        comp = hlo.comp_of[instr]
        if comp == body:
            return instr
        if comp not in hlo.caller:
            return None
        instr = hlo.caller[comp]
    return None


def op_name(hlo: Hlo, instr: str, depth: int = 0) -> str:
    """The source an operation's metadata names (the first found inside it for a fusion or a
    loop), or '' where none is recorded."""
    m = _OP_NAME.search(hlo.text[instr])
    if m:
        return m.group(1)
    if depth < 4:
        for c in hlo.calls[instr]:
            for i in hlo.body.get(c, []):
                name = op_name(hlo, i, depth + 1)
                if name:
                    return name
    return ""


def operand_name(hlo: Hlo, instr: str) -> str:
    """For an operation without metadata (a YNNPACK dot fusion): the source its operands' metadata
    names, a backward one first (a dot fed by the backward pass is part of it)."""
    args = hlo.text[instr].split("fusion(", 1)[-1].split(")", 1)[0]
    names = []
    for a in re.findall(r"%([\w.\-]+)", args):
        if a in hlo.text:
            name = op_name(hlo, a)
            if "ValueFormer" in name:
                names.append(name)
    back = [n for n in names if "transpose(" in n]
    return (back or names or [""])[0]


def signature(hlo: Hlo, instr: str) -> str:
    """`kind out <- operands` of an operation (a dot fusion: its dot's operand shapes)."""
    rest = hlo.text[instr]
    out = rest.split(" ", 1)[0]
    for c in hlo.calls[instr]:
        for i in hlo.body.get(c, []):
            t = hlo.text[i]
            if " dot(" in t:
                shapes = re.findall(r"(?:bf16|f32|f16|s32)\[[\d,]*\]", _params_text(hlo, c))
                return f"dot {' x '.join(shapes)} -> {t.split(' ', 1)[0]}"
    kind = re.search(r"\b([a-z\-]+)\(", rest)
    return f"{kind.group(1) if kind else '?'} -> {out}"


def _params_text(hlo: Hlo, comp: str) -> str:
    return " ".join(
        hlo.text[i].split("{", 1)[0] for i in hlo.body[comp] if "parameter(" in hlo.text[i]
    )


def holds_gather(hlo: Hlo, instr: str, depth: int = 0) -> bool:
    """Whether an operation is, or fuses, a gather (the batch's rows from the feature store)."""
    if " gather(" in hlo.text[instr]:
        return True
    return depth < 3 and any(
        holds_gather(hlo, i, depth + 1) for c in hlo.calls[instr] for i in hlo.body.get(c, [])
    )


def part_of(name: str, sig: str, gathers: bool = False) -> str:
    """A coarse part of the step, from an operation's source; a matmul (whose fusion keeps no
    source) is forward or backward by the values it reads."""
    back = "transpose(" in name
    if sig.startswith("dot "):
        return f"matmuls, {'backward' if back else 'forward'}"
    if re.search(r"Dropout_\d+/", name):
        return "dropout masks and their use"
    if re.search(r"threefry|random_bits|random_split|random_fold_in|random_wrap", name):
        return "random bits (sampling keys)"
    m = re.search(r"ValueFormer\)*/(\w+)(?:/(\w+))?", name)
    if m:
        part = m.group(1)
        if part.startswith("layers_"):
            sub = m.group(2) or ""
            part = (
                f"{part}/{'attention' if sub in ('self_attn', 'norm1') else 'ffn' if sub else ''}"
            )
        return f"{part} ({'backward' if back else 'forward'})"
    if gathers or re.search(r"gather|dynamic_slice|sample|cumsum|searchsorted|row", name):
        return "sampling + gathering"
    return "optimizer, loss, the rest"


@dataclass(frozen=True)
class StepProfile:
    """Thread-ns per step of the training loop: by step-level operation and by part."""

    steps: int
    per_op: dict[str, float]  # step-level operation -> thread-ns per step
    parts: dict[str, float]  # part of the step -> thread-ns per step
    labels: dict[str, tuple[str, str]]  # operation -> (its source, its shapes)
    outside_ns: float  # thread-ns of the epoch outside the training loop (validation), in all
    wall_s: float  # the profiled epoch's wall seconds

    @property
    def total(self) -> float:
        return sum(self.per_op.values())


def profile(cfg, steps: int, rows: int | None = None) -> StepProfile:
    c, anns = corpus(cfg, rows)
    val = [0]
    data, _ = build_train_data(c, anns, cfg, n_stages=6, val_episodes=val)
    trainer = make_train(cfg, data, steps * cfg.train.batch_size)
    hp = jax.tree.map(lambda x: x[None], HParams.from_config(cfg))
    epoch = jax.jit(jax.vmap(trainer.epoch, in_axes=(0, 0, None)), donate_argnums=0)
    state = jax.jit(jax.vmap(trainer.init))(hp)
    compiled = epoch.lower(state, hp, data).compile()
    hlo = parse_hlo(compiled.as_text())
    body = training_body(hlo)
    state, m = epoch(state, hp, data)  # warm
    jax.block_until_ready(m)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        with jax.profiler.trace(d):
            state, m = epoch(state, hp, data)
            jax.block_until_ready(m)
        wall = time.perf_counter() - t0
        (path,) = glob.glob(f"{d}/plugins/profile/*/*.xplane.pb")
        trace = jax.profiler.ProfileData.from_file(path)
    cpu = trace.find_plane_with_name("/host:CPU")
    per_op = collections.Counter()
    for line in cpu.lines:
        events = sorted(
            (e for e in line.events if dict(e.stats).get("hlo_op")),
            key=lambda e: (e.start_ns, -e.duration_ns),
        )
        # Exclusive time: an event's duration less that of the events nested in it on its thread.
        stack: list[list] = []
        for e in events:
            while stack and stack[-1][0].end_ns <= e.start_ns:
                _close(stack, hlo, body, per_op)
            if stack:
                stack[-1][1] -= e.duration_ns
            stack.append([e, e.duration_ns])
        while stack:
            _close(stack, hlo, body, per_op)
    outside = per_op.pop(None, 0.0)
    parts = collections.Counter()
    labels = {}
    for op, ns in per_op.items():
        name, sig = op_name(hlo, op), signature(hlo, op)
        if not name:
            name = operand_name(hlo, op)
            sig = f"{sig} (reads values of the line's source)" if name else sig
        labels[op] = (name, sig)
        parts[part_of(name, sig, "ValueFormer" not in name and holds_gather(hlo, op))] += ns
    per_step = lambda c: {k: v / steps for k, v in c.items()}  # noqa: E731
    return StepProfile(steps, per_step(per_op), per_step(parts), labels, outside, wall)


def print_profile(cfg, p: StepProfile, top: int) -> None:
    ms, total = 1e-6, p.total
    print(
        f"{cfg.model.matmul} matmuls, {p.steps} steps of batch {cfg.train.batch_size}: "
        f"{total * ms:.1f} thread-ms per step in the training loop "
        f"(epoch wall {p.wall_s / p.steps * 1e3:.1f} ms per step under the profiler, validation "
        f"and the rest {p.outside_ns * ms:.1f} thread-ms apart)"
    )
    print(f"{'part of the step':44s} {'thread-ms/step':>14s} {'share':>6s}")
    for part, ns in sorted(p.parts.items(), key=lambda kv: -kv[1]):
        print(f"{part:44s} {ns * ms:14.1f} {ns / total:6.1%}")
    print(f"\nthe {top} costliest operations of the step (thread-ms per step):")
    for op, ns in sorted(p.per_op.items(), key=lambda kv: -kv[1])[:top]:
        name, sig = p.labels[op]
        where = re.sub(r"^jit\(epoch\)/(vmap\(\)/)?(while/body/)?(closed_call/)?", "", name)
        print(f"{ns * ms:8.2f}  {op:34s} {where[:70]:70s} {sig[:80]}")


MATMUL_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::_addmm_activation")


def profile_torch(cfg, steps: int, top: int, rows: int | None = None) -> tuple[float, float]:
    """The PyTorch twin's step (`bench_train`'s, bf16 autocast or float32 as `cfg`'s matmul,
    with the last layer for the last token alone) under `torch.profiler`: prints the self CPU
    time per aten operator; returns (ms per step, of which matmuls)."""
    import torch
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    from experiments.bench_train import torch_stepper
    from vfjax.ops import matmul_of

    mode = "bf16-last" if matmul_of(cfg.model.matmul) == "bfloat16" else "eager-last"
    run, _ = torch_stepper(cfg, mode, rows=rows)
    run(2)
    t0 = time.perf_counter()
    with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
        run(steps)
    wall = time.perf_counter() - t0
    ops = sorted(prof.key_averages(), key=lambda r: -r.self_cpu_time_total)
    total = sum(r.self_cpu_time_total for r in ops)  # microseconds
    mm = sum(r.self_cpu_time_total for r in ops if r.key in MATMUL_OPS)
    ms = 1e-3 / steps
    print(
        f"\nPyTorch twin ({mode}, {torch.get_num_threads()} threads), {steps} steps: "
        f"{wall / steps * 1e3:.1f} ms per step under the profiler; self CPU time "
        f"{total * ms:.1f} ms per step, of which matmuls ({', '.join(MATMUL_OPS)}) "
        f"{mm * ms:.1f} ms ({mm / total:.1%})"
    )
    for r in ops[:top]:
        print(f"{r.self_cpu_time_total * ms:8.2f}  {r.key:40s} x{r.count // steps}")
    return total * ms, mm * ms


def _close(stack, hlo, body, per_op):
    e, excl = stack.pop()
    op = step_op(hlo, dict(e.stats)["hlo_op"], body)
    per_op[op] += max(excl, 0)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument(
        "--matmul",
        default="auto",
        choices=("bfloat16", "float32", "auto"),
        help="the training matmul (default: what model.matmul=auto picks on this machine)",
    )
    ap.add_argument("--steps", type=int, default=4)
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--set", nargs="*", default=[], help="more config overrides, key=value")
    ap.add_argument(
        "--torch",
        action="store_true",
        help="also profile the PyTorch twin's step in the same precision (torch.profiler)",
    )
    args = ap.parse_args()
    from vfjax.ops import matmul_of

    matmul = matmul_of(args.matmul)
    cfg = override(get_config("paper-main"), [f"model.matmul={matmul}", *args.set])
    print_profile(cfg, profile(cfg, args.steps), args.top)
    if args.torch:
        profile_torch(cfg, args.steps, args.top)


if __name__ == "__main__":
    main()
