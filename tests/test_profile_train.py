"""experiments/profile_train.py: XLA's own profile of the training step, read back and attributed
to the step's operations. The HLO reader on a literal module (nested loops, fusions, conditional
branches), then the whole profile at toy shapes on the CPU. No speed is asserted: only that each
event lands where it ran (an operation of the training loop, however deeply nested, or outside
it), that the parts add up to the total and fit in the wall time, and that the matmuls are
found both ways, with at least the FLOPs the model's shapes put in them."""

from __future__ import annotations

import pytest

from experiments import profile_train as P
from vfjax.config import get_config, override

TOY = ["model.view_dim=32", "model.d_model=32", "model.n_heads=2", "train.batch_size=16"]

MODULE = """HloModule jit_epoch, is_scheduled=true

%fused_computation.1 (param_0: f32[4,8], param_1: f32[8,2]) -> f32[4,2] {
  %param_0 = f32[4,8]{1,0} parameter(0)
  %param_1 = f32[8,2]{1,0} parameter(1)
  ROOT %dot.1 = f32[4,2]{1,0} dot(%param_0, %param_1), lhs_contracting_dims={1}, rhs_contracting_dims={0}
}

%bits_body (p: (s32[], u32[4])) -> (s32[], u32[4]) {
  %p = (s32[], u32[4]) parameter(0)
  ROOT %xor.1 = u32[4]{0} xor(%p, %p), metadata={op_name="jit(epoch)/while/body/jvp(ValueFormer)/layers_0/Dropout_0/xor"}
}

%bits_cond (p: (s32[], u32[4])) -> pred[] {
  %p = (s32[], u32[4]) parameter(0)
  ROOT %lt = pred[] compare(%p, %p), direction=LT
}

%branch_a (x: f32[2]) -> f32[2] {
  %x = f32[2]{0} parameter(0)
  ROOT %neg.1 = f32[2]{0} negate(%x), metadata={op_name="jit(epoch)/while/body/optax/neg"}
}

%branch_b (x: f32[2]) -> f32[2] {
  ROOT %x = f32[2]{0} parameter(0)
}

%train_body (s: (s32[], f32[4,8])) -> (s32[], f32[4,8]) {
  %s = (s32[], f32[4,8]) parameter(0)
  %w = f32[8,2]{1,0} constant({...}), metadata={op_name="jit(epoch)/while/body/jvp(ValueFormer)/vision_proj/convert_element_type"}
  %ynn_fusion.1 = f32[4,2]{1,0} fusion(%s, %w), kind=kCustom, calls=%fused_computation.1, backend_config={"fusion_config":{"kind":"__ynn_fusion"}}
  %while.2 = (s32[], u32[4]) while(%s), condition=%bits_cond, body=%bits_body, metadata={op_name="jit(epoch)/while/body/jvp(ValueFormer)/layers_0/Dropout_0/while"}
  ROOT %conditional.1 = f32[2]{0} conditional(%s, %s, %s), branch_computations={%branch_a, %branch_b}
}

%train_cond (s: (s32[], f32[4,8])) -> pred[] {
  %s = (s32[], f32[4,8]) parameter(0)
  ROOT %lt.2 = pred[] compare(%s, %s), direction=LT
}

%val_body (s: (s32[], f32[4,8])) -> (s32[], f32[4,8]) {
  ROOT %s = (s32[], f32[4,8]) parameter(0)
}

ENTRY %main.9 (a: f32[4,8]) -> f32[4,8] {
  %a = f32[4,8]{1,0} parameter(0)
  %while.1 = (s32[], f32[4,8]) while(%a), condition=%train_cond, body=%train_body
  ROOT %while.3 = (s32[], f32[4,8]) while(%while.1), condition=%train_cond, body=%val_body
}
"""


def test_the_hlo_reader_charges_nested_operations_to_the_step_operation_holding_them():
    hlo = P.parse_hlo(MODULE)
    assert hlo.module == "jit_epoch" and hlo.entry == "main.9"
    # The training loop is the entry's larger while (validation's holds less).
    assert P.training_loop(hlo) == ("while.1", "train_body")
    # A loop's body and condition, a fusion's computation and both branches are each called.
    assert hlo.caller["bits_body"] == hlo.caller["bits_cond"] == "while.2"
    assert hlo.caller["fused_computation.1"] == "ynn_fusion.1"
    assert hlo.caller["branch_a"] == hlo.caller["branch_b"] == "conditional.1"
    assert set(hlo.calls["while.1"]) == {"train_cond", "train_body"}
    # Charged to the step-level operation that holds them; validation's are outside the step.
    assert P.step_op(hlo, "xor.1", "train_body") == "while.2"  # dropout bits in a nested loop
    assert P.step_op(hlo, "dot.1", "train_body") == "ynn_fusion.1"
    assert P.step_op(hlo, "neg.1", "train_body") == "conditional.1"
    assert P.step_op(hlo, "ynn_fusion.1", "train_body") == "ynn_fusion.1"
    assert P.step_op(hlo, "while.3", "train_body") is None
    # Named by the source its metadata records (inside a loop: its body's); a dot fusion, which
    # keeps none, by its shapes and the values it reads.
    name = P.op_name(hlo, "while.2")
    assert P.part_of(name, P.signature(hlo, "while.2")) == "dropout masks and their use"
    sig = P.signature(hlo, "ynn_fusion.1")
    assert sig.startswith("dot f32[4,8] x f32[8,2] -> f32[4,2]")
    assert P.op_name(hlo, "ynn_fusion.1") == ""
    assert P.operand_names(hlo, "ynn_fusion.1") == [
        "jit(epoch)/while/body/jvp(ValueFormer)/vision_proj/convert_element_type"
    ]
    assert P.part_of(P.operand_names(hlo, "ynn_fusion.1")[0], sig) == "matmuls, forward"
    assert P.part_of("transpose(jvp(ValueFormer))/layers_0/linear1/x", sig) == "matmuls, backward"


def test_the_union_of_intervals_counts_overlaps_once():
    assert P._union([(0, 10), (5, 15), (20, 30), (21, 22)]) == 25
    assert P._union([]) == 0


@pytest.mark.slow
def test_the_profile_charges_every_event_to_the_training_loop_or_validation():
    # bf16: the custom-gradient path, whose dots are the harder to name.
    cfg = override(get_config("paper-main"), [*TOY, "model.matmul=bfloat16"])
    p = P.profile(cfg, steps=3, rows=1600)
    assert p.total > 0 and p.outside_ns > 0  # validation ran, and was kept apart
    assert sum(p.parts.values()) == pytest.approx(p.total)
    assert p.parts["matmuls, forward"] > 0 and p.parts["matmuls, backward"] > 0
    # The dropout draws run in loops nested in the step: charged to the step, not outside it.
    assert p.parts["dropout masks and their use"] > 0
    for part in ("layers_0/ffn (forward)", "layers_0/ffn (backward)"):
        assert p.parts.get(part, 0) > 0, part
    # The loop's wall time bounds what ran in it on each thread and the matmuls' union.
    assert 0 < p.matmul_wall_ns <= p.loop_wall_ns
    assert all(0 < b <= p.loop_wall_ns * 1.001 for b in p.thread_busy_ns)
    assert set(p.labels) == set(p.per_op)
    with pytest.raises(ValueError, match="at least 2"):
        P.profile(cfg, steps=1, rows=1600)


@pytest.mark.slow
def test_the_torch_profile_finds_the_twins_matmuls():
    import torch

    cfg = override(get_config("paper-main"), TOY)
    p = P.profile_torch(cfg, steps=2, top=3, rows=1600)
    # The operators' self times are parts of the step's wall time on the thread that runs
    # them, and account for most of it (the rest is Python between them: 7 % measured at these
    # shapes on 2 busy cores); the matmuls are a part of theirs.
    assert 0 < p.matmul_ms < p.self_ms <= p.wall_ms * 1.02
    assert p.self_ms >= 0.5 * p.wall_ms
    # The matmuls found hold at least the vision projection's forward and weight gradient
    # (2 B S F D FLOPs each; its input needs no gradient), and ran no faster than a CPU can.
    m, batch = cfg.model, cfg.train.batch_size
    projection = 2 * batch * m.seq_len * m.n_views * m.view_dim * m.d_model * 1e-9
    assert p.matmul_gflop >= 2 * projection
    assert p.matmul_gflops < 4000 * torch.get_num_threads()
