"""Where the training step's time goes: XLA's own profile of the epoch program, per operation.

Traces one epoch of the vfjax training program at the paper's main shapes (the corpus and
shapes of `bench_train.py`) with `jax.profiler`, reads the trace XLA's CPU runtime wrote (one
event per executed HLO thunk, on each thread of its pool) with `jax.profiler.ProfileData`, and
charges each event's exclusive time to the operation of the training step it ran for (an
operation inside a fusion, a loop or a call is charged to the step-level operation that holds
it; validation, which the epoch runs after its steps, is kept apart). Each step-level operation
is named by the source its HLO metadata records (`ValueFormer/layers_0/linear1`, forward or
backward) or, where the metadata is gone (XLA's YNNPACK dot fusions), by the sources of the
values it reads and by its shapes.

Prints, per step: the training loop's wall time (from its first operation's event to its
last), the thread-ms of each part of the step and of its costliest operations (each
operation's wall time on the thread that ran it, added over the pool's threads: independent
operations that run at the same time on two threads both count, so the total can pass the wall
time), and the wall time during which at least one matmul ran (the union of the matmuls'
intervals over the threads). With `--torch`, the PyTorch twin's step in the same precision
under `torch.profiler` (self CPU time per aten operator, the matmuls' share).
Run: `python experiments/profile_train.py [--matmul auto] [--steps 4] [--top 30] [--torch]`.
"""

from __future__ import annotations

import argparse
import collections
import glob
import re
import tempfile
from dataclasses import dataclass

import jax

from experiments.bench_train import corpus
from vfjax.config import get_config, override
from vfjax.data import build_train_data
from vfjax.train import HParams, make_train

# The PyTorch operators that are matmuls (torch.profiler's names).
MATMUL_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::_addmm_activation")

_MODULE = re.compile(r"^HloModule ([\w.\-]+)")
_INSTR = re.compile(r"^\s*(?:ROOT )?%([\w.\-]+) = (.*)$")
_COMP = re.compile(r"^(?:ENTRY )?%([\w.\-]+) .*\{$")
# A called computation, or a braced list of them (`branch_computations={%a, %b}`).
_CALLS = re.compile(
    r"\b(?:calls|body|condition|to_apply|branch_computations)=(\{[^}]*\}|%[\w.\-]+)"
)
_OP_NAME = re.compile(r'op_name="([^"]*)"')


@dataclass(frozen=True)
class Hlo:
    """The optimized module's instructions: where each one is, what it calls, its metadata."""

    module: str  # the module's name, as the trace's events record it (`jit_epoch`)
    comp_of: dict[str, str]  # instruction -> the computation holding it
    caller: dict[str, str]  # computation -> the instruction that calls it
    calls: dict[str, list[str]]  # instruction -> the computations it calls
    instrs: dict[str, list[str]]  # computation -> its instructions
    text: dict[str, str]  # instruction -> its line (after "name = ")
    entry: str


def parse_hlo(txt: str) -> Hlo:
    """An optimized HLO module's text (`compiled.as_text()`) read into `Hlo`."""
    module, entry, comp = "", "", None
    comp_of, caller, calls, instrs, text = {}, {}, {}, {}, {}
    for line in txt.splitlines():
        if m := _MODULE.match(line):
            module = m.group(1)
            continue
        m = _COMP.match(line)
        if m and not line.startswith(" "):
            comp = m.group(1)
            instrs[comp] = []
            if line.startswith("ENTRY"):
                entry = comp
            continue
        m = _INSTR.match(line)
        if m and comp is not None:
            name, rest = m.groups()
            comp_of[name], text[name] = comp, rest
            instrs[comp].append(name)
            called = []
            for group in _CALLS.findall(rest):
                called += [c.strip(" %") for c in group.strip("{}").split(",") if c.strip(" %")]
            calls[name] = called
            for c in called:
                caller[c] = name
    return Hlo(module, comp_of, caller, calls, instrs, text, entry)


def training_loop(hlo: Hlo) -> tuple[str, str]:
    """(the epoch's training while loop, its body): of the entry's while loops, the one holding
    the most instructions (validation's scan holds the forward alone)."""

    def size(comp, seen):
        n = 0
        for i in hlo.instrs.get(comp, []):
            n += 1
            for c in hlo.calls[i]:
                if c not in seen:
                    seen.add(c)
                    n += size(c, seen)
        return n

    whiles = [i for i in hlo.instrs[hlo.entry] if " while(" in hlo.text[i]]
    if not whiles:
        raise ValueError("the epoch program has no while loop (XLA removes one of one step)")
    best = max(whiles, key=lambda w: size(_body_of(hlo, w), set()))
    return best, _body_of(hlo, best)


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
            for i in hlo.instrs.get(c, []):
                name = op_name(hlo, i, depth + 1)
                if name:
                    return name
    return ""


def operand_names(hlo: Hlo, instr: str) -> list[str]:
    """The model sources the metadata of an operation's operands names (for a YNNPACK dot fusion,
    which keeps none of its own), those of the backward pass first."""
    args = hlo.text[instr].split("(", 1)[-1].split(")", 1)[0]
    names = []
    for a in re.findall(r"%([\w.\-]+)", args):
        name = op_name(hlo, a) if a in hlo.text else ""
        if "ValueFormer" in name and name not in names:
            names.append(name)
    return sorted(names, key=lambda n: "transpose(" not in n)


def signature(hlo: Hlo, instr: str) -> str:
    """`kind -> out` of an operation; for a dot fusion its operand shapes."""
    rest = hlo.text[instr]
    out = rest.split(" ", 1)[0]
    for c in hlo.calls[instr]:
        for i in hlo.instrs.get(c, []):
            t = hlo.text[i]
            if " dot(" in t:
                shapes = re.findall(r"(?:bf16|f32|f16|s32)\[[\d,]*\]", _params_text(hlo, c))
                return f"dot {' x '.join(shapes)} -> {t.split(' ', 1)[0]}"
    kind = re.search(r"\b([a-z\-]+)\(", rest)
    return f"{kind.group(1) if kind else '?'} -> {out}"


def _params_text(hlo: Hlo, comp: str) -> str:
    return " ".join(
        hlo.text[i].split("{", 1)[0] for i in hlo.instrs[comp] if "parameter(" in hlo.text[i]
    )


def holds_gather(hlo: Hlo, instr: str, depth: int = 0) -> bool:
    """Whether an operation is, or fuses, a gather (the batch's rows from the feature store)."""
    if " gather(" in hlo.text[instr]:
        return True
    return depth < 3 and any(
        holds_gather(hlo, i, depth + 1) for c in hlo.calls[instr] for i in hlo.instrs.get(c, [])
    )


def part_of(name: str, sig: str, gathers: bool = False) -> str:
    """A coarse part of the step, from an operation's source. A matmul (whose fusion keeps no
    source; `name` is then its operands') is backward when it reads a value of the backward
    pass, forward otherwise."""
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
    """One profiled epoch, per training step: thread-ns by step-level operation and by part, and
    wall-ns of the loop and of its matmuls."""

    steps: int
    per_op: dict[str, float]  # step-level operation -> thread-ns per step
    parts: dict[str, float]  # part of the step -> thread-ns per step
    labels: dict[str, tuple[str, str]]  # operation -> (its source, its shapes)
    loop_wall_ns: float  # the training loop's wall ns per step (its first event to its last)
    matmul_wall_ns: float  # wall ns per step during which at least one matmul ran
    thread_busy_ns: tuple[float, ...]  # per thread: ns per step running the loop's operations
    outside_ns: float  # thread-ns per step of the epoch outside the training loop (validation)

    @property
    def total(self) -> float:
        return sum(self.per_op.values())


def profile(cfg, steps: int, rows: int | None = None) -> StepProfile:
    """Profile one epoch of `steps` training steps (at least 2: XLA removes a loop of one) on
    `bench_train`'s random corpus of `rows` rows."""
    if steps < 2:
        raise ValueError(f"--steps must be at least 2 (XLA unrolls a loop of one), got {steps}")
    c, anns = corpus(cfg, rows)
    data, _ = build_train_data(c, anns, cfg, n_stages=6, val_episodes=[0])
    trainer = make_train(cfg, data, steps * cfg.train.batch_size)
    hp = jax.tree.map(lambda x: x[None], HParams.from_config(cfg))
    epoch = jax.jit(jax.vmap(trainer.epoch, in_axes=(0, 0, None)), donate_argnums=0)
    state = jax.jit(jax.vmap(trainer.init))(hp)
    compiled = epoch.lower(state, hp, data).compile()  # the program profiled is this one
    hlo = parse_hlo(compiled.as_text())
    _, body = training_loop(hlo)
    state, m = compiled(state, hp, data)  # warm
    jax.block_until_ready(m)
    with tempfile.TemporaryDirectory() as d:
        with jax.profiler.trace(d):
            state, m = compiled(state, hp, data)
            jax.block_until_ready(m)
        (path,) = glob.glob(f"{d}/plugins/profile/*/*.xplane.pb")
        trace = jax.profiler.ProfileData.from_file(path)
    cpu = trace.find_plane_with_name("/host:CPU")
    per_op = collections.Counter()
    busy, dot_spans, first, last = [], [], None, None
    top_of: dict[str, str | None] = {}  # an event's operation -> the step's operation holding it
    is_dot: dict[str, bool] = {}
    for line in cpu.lines:
        events = []
        for e in line.events:
            stats = dict(e.stats)
            if stats.get("hlo_module") == hlo.module and stats.get("hlo_op"):
                op = stats["hlo_op"]
                events.append((e.start_ns, e.end_ns, op))
                if op not in top_of:
                    top_of[op] = step_op(hlo, op, body)
                    is_dot[op] = signature(hlo, op).startswith("dot ")
        events.sort(key=lambda e: (e[0], -e[1]))
        # Exclusive time: an event's duration less the part of it that events nested in it on
        # its thread cover.
        stack: list[list] = []
        charged = collections.Counter()
        for start, end, op in events:
            while stack and stack[-1][1] <= start:
                _close(stack, charged)
            if stack:
                stack[-1][3] -= min(end, stack[-1][1]) - start
            stack.append([start, end, op, end - start])
        while stack:
            _close(stack, charged)
        line_busy = 0.0
        for op, ns in charged.items():
            top = top_of[op]
            per_op[top] += ns
            line_busy += ns if top is not None else 0.0
        busy.append(line_busy)
        for start, end, op in events:
            top = top_of[op]
            if top is None:
                continue
            # The loop's wall: from the first event of its operations to the last (its while
            # thunk's own event ends at once, the body running as a continuation).
            first = start if first is None else min(first, start)
            last = end if last is None else max(last, end)
            if top == op and is_dot[op]:
                dot_spans.append((start, end))
    outside = per_op.pop(None, 0.0)
    parts = collections.Counter()
    labels = {}
    for op in per_op:
        name, sig = op_name(hlo, op), signature(hlo, op)
        if not name:
            read = operand_names(hlo, op)
            name = read[0] if read else ""
            sig = f"{sig}, reads {' | '.join(_short(n) for n in read)}" if read else sig
        labels[op] = (name, sig)
        parts[part_of(name, sig, "ValueFormer" not in name and holds_gather(hlo, op))] += per_op[op]
    per_step = lambda c: {k: v / steps for k, v in c.items()}  # noqa: E731
    return StepProfile(
        steps,
        per_step(per_op),
        per_step(parts),
        labels,
        (last - first) / steps if first is not None else 0.0,
        _union(dot_spans) / steps,
        tuple(b / steps for b in busy if b > 0),
        outside / steps,
    )


def _close(stack, charged):
    *_, op, excl = stack.pop()
    charged[op] += max(excl, 0)


def _union(spans) -> float:
    """The length of the union of (start, end) intervals."""
    total, reach = 0.0, None
    for start, end in sorted(spans):
        if reach is None or start > reach:
            total += end - start
            reach = end
        elif end > reach:
            total += end - reach
            reach = end
    return total


def _short(name: str) -> str:
    return re.sub(r"^jit\(epoch\)/(vmap\(\)/)?(while/body/)?(closed_call/)?", "", name)


def print_profile(cfg, p: StepProfile, top: int) -> None:
    ms, total = 1e-6, p.total
    busy = " and ".join(f"{b * ms:.0f}" for b in p.thread_busy_ns)
    print(
        f"{cfg.model.matmul} matmuls, {p.steps} steps of batch {cfg.train.batch_size}: the "
        f"training loop {p.loop_wall_ns * ms:.1f} ms wall per step; {total * ms:.1f} thread-ms "
        f"per step (the threads busy {busy} ms); at least one matmul running "
        f"{p.matmul_wall_ns * ms:.1f} ms of it ({p.matmul_wall_ns / p.loop_wall_ns:.0%}); "
        f"validation apart ({p.outside_ns * ms:.1f} thread-ms per step)"
    )
    print(f"{'part of the step':44s} {'thread-ms/step':>14s} {'share':>6s}")
    for part, ns in sorted(p.parts.items(), key=lambda kv: -kv[1]):
        print(f"{part:44s} {ns * ms:14.1f} {ns / total:6.1%}")
    print(f"\nthe {top} costliest operations of the step (thread-ms per step):")
    for op, ns in sorted(p.per_op.items(), key=lambda kv: -kv[1])[:top]:
        name, sig = p.labels[op]
        where = "" if sig.startswith("dot ") else _short(name)
        print(f"{ns * ms:8.2f}  {op:30s} {where[:60]:60s} {sig[:150]}")


@dataclass(frozen=True)
class TorchProfile:
    """The PyTorch twin's step under torch.profiler, per step: its wall time, the operators' self
    CPU time (on the thread that runs them: the parts of the wall time the operators account
    for), of which matmuls' (`MATMUL_OPS`), and the matmuls' floating-point operations as the
    profiler counts them from their shapes."""

    wall_ms: float
    self_ms: float
    matmul_ms: float
    matmul_gflop: float

    @property
    def matmul_gflops(self) -> float:
        """The matmuls' rate (GFLOP/s): their FLOPs over their own time."""
        return self.matmul_gflop / (self.matmul_ms * 1e-3)


def profile_torch(cfg, steps: int, top: int, rows: int | None = None) -> TorchProfile:
    """The PyTorch twin's step (`bench_train`'s, bf16 autocast or float32 as `cfg`'s matmul,
    with the last layer for the last token alone) under `torch.profiler`: prints the self CPU
    time per aten operator and returns the step's `TorchProfile`."""
    import torch
    from torch.profiler import ProfilerActivity
    from torch.profiler import profile as torch_profile

    from experiments.bench_train import torch_stepper
    from vfjax.ops import matmul_of

    mode = "bf16-last" if matmul_of(cfg.model.matmul) == "bfloat16" else "eager-last"
    run, _ = torch_stepper(cfg, mode, rows=rows)
    run(2)
    with torch_profile(activities=[ProfilerActivity.CPU], with_flops=True) as prof:
        wall = run(steps)
    ops = sorted(prof.key_averages(), key=lambda r: -r.self_cpu_time_total)
    total = sum(r.self_cpu_time_total for r in ops)  # microseconds
    mm = sum(r.self_cpu_time_total for r in ops if r.key in MATMUL_OPS)
    flop = sum(r.flops for r in ops if r.key in MATMUL_OPS)
    ms = 1e-3 / steps
    p = TorchProfile(wall / steps * 1e3, total * ms, mm * ms, flop / steps * 1e-9)
    print(
        f"\nPyTorch twin ({mode}, {torch.get_num_threads()} threads), {steps} steps: "
        f"{p.wall_ms:.1f} ms wall per step under the profiler; self CPU time "
        f"{p.self_ms:.1f} ms per step, of which matmuls ({', '.join(MATMUL_OPS)}) "
        f"{p.matmul_ms:.1f} ms ({mm / total:.1%}; {p.matmul_gflop:.3g} GFLOP per step, "
        f"{p.matmul_gflops:.3g} GFLOP/s)"
    )
    for r in ops[:top]:
        print(f"{r.self_cpu_time_total * ms:8.2f}  {r.key:40s} x{r.count // steps}")
    return p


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
