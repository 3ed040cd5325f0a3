"""experiments/profile_train.py: XLA's own profile of the training step, read back and attributed
to the step's operations, at toy shapes on the CPU. No timing is asserted: only that the trace is
found and read, that every event lands on an operation of the training loop or outside it
(validation), that the parts add up to the total, and that the matmuls are found both ways."""

from __future__ import annotations

import pytest

from experiments import profile_train as P
from vfjax.config import get_config, override

TOY = [
    "model.view_dim=32",
    "model.d_model=32",
    "model.n_heads=2",
    "train.batch_size=16",
]


@pytest.mark.parametrize("matmul", ["bfloat16"])  # the custom-gradient path, the harder to name
def test_the_profile_charges_every_event_to_the_training_loop_or_validation(matmul):
    cfg = override(get_config("paper-main"), [*TOY, f"model.matmul={matmul}"])
    p = P.profile(cfg, steps=3, rows=1600)
    assert p.total > 0 and p.outside_ns > 0  # validation ran, and was kept apart
    assert sum(p.parts.values()) == pytest.approx(p.total)
    assert p.parts["matmuls, forward"] > 0 and p.parts["matmuls, backward"] > 0
    # The parts of the model the step runs, forward and backward, are found by their source.
    for part in ("layers_0/ffn (forward)", "layers_0/ffn (backward)"):
        assert p.parts.get(part, 0) > 0, part
    # Every operation charged is named: by its source or by its shapes.
    assert all(name or sig for name, sig in p.labels.values())
    assert set(p.labels) == set(p.per_op)


def test_the_torch_profile_finds_the_twins_matmuls():
    cfg = override(get_config("paper-main"), [*TOY, "model.matmul=float32"])
    total_ms, matmul_ms = P.profile_torch(cfg, steps=2, top=3, rows=1600)
    assert 0 < matmul_ms < total_ms
