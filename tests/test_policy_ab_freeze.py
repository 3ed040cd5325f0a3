"""The freeze kind of `vf sim` (the second policy A/B's harmful mistake): a real simulated dataset
of two episodes, one whose cube starts in the freeze region and one outside it.

Seed 0 draws the cube at x = 0.127 m for episode 0 (in the region: the policy freezes after the
lift, then the operator carries) and x = 0.090 m for episode 1 (outside: a clean rollout).
Physics, rendering and lerobot's writer are the real ones, at 2 frames/s and 32x40 px.
"""

import json
import os

import numpy as np
import pytest

import features.sim  # noqa: F401  (before mujoco: it chooses headless GL)

pytest.importorskip("mujoco")
pytest.importorskip("lerobot")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("SVT_LOG", "1")

import pyarrow.parquet as pq

from features.sim import episodes as E
from features.sim import generate
from features.sim.closed_loop import ARM_JOINTS, bad_frames, still_after

FPS = 2


@pytest.fixture(scope="module")
def freeze_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("freeze") / "ds"
    generate.generate("transfer-cube", out, 2, seed=0, mix={"freeze": 1}, fps=FPS,
                      camera_hw=(32, 40), workers=1)  # fmt: skip
    sim = json.loads((out / "annotations" / "sim.json").read_text())
    table = pq.read_table(sorted((out / "data").rglob("*.parquet")))
    keys = ("episode_index", "action", "intervention", "observation.state")
    cols = {c: np.asarray(table[c].to_pylist()) for c in keys}
    return sim, cols


def test_the_freeze_depends_on_where_the_cube_starts():
    for i in range(12):
        plan = E.make_plan("transfer-cube", "freeze", 3, i)
        inside = plan.objects[0] >= E.FREEZE_REGION_X
        (freeze,) = plan.perturbations if inside else (None,)
        assert (freeze is not None) == inside
        if inside:
            assert E.FREEZE_S[0] <= freeze.takeover.reaction_s <= E.FREEZE_S[1]
    # the kind is not in the default mix, and the older kinds draw as they did without objects
    assert "freeze" not in E.DEFAULT_MIX
    objects = np.array([0.15, 0.5, 0.05, 1, 0, 0, 0])
    for kind in ("clean", "retry", "collapse", "stuck", "takeover", "slow-takeover"):
        a = E.perturbations("transfer-cube", kind, E.episode_rng(5, 1))
        assert a == E.perturbations("transfer-cube", kind, E.episode_rng(5, 1), objects)


def test_in_the_region_the_policy_freezes_after_the_lift_and_the_operator_carries(freeze_set):
    sim, cols = freeze_set
    frozen, clean = sim["episodes"]
    assert frozen["plan"]["objects"][0] >= E.FREEZE_REGION_X > clean["plan"]["objects"][0]
    (p,) = frozen["plan"]["perturbations"]
    assert p["type"] == "Freeze" and frozen["kind"] == "freeze" and frozen["source"] == "hil"
    (m,) = frozen["mistakes"]
    (t0, t1) = frozen["takeovers"][0]
    assert m["cause"] == "freeze" and m["takeover"] == [t0, t1] and m["end_s"] == t1
    # after the lift (stage 2 reached), motionless for the drawn time, then the operator
    assert frozen["stage_times"][1] <= m["start_s"]
    # (the operator waits for the next frame to take over)
    wait = t0 - m["start_s"] - p["takeover"]["reaction_s"]
    assert -1e-6 <= wait < 1 / FPS
    assert frozen["stage_times"][2] > t1 - 0.5  # the handover comes after the operator's carry
    assert frozen["outcome"] == "success" and [m["start_s"], t1, 0.6] in frozen["intervals"]
    assert "froze" in frozen["reason"]
    # the recorded frames: the frozen ones hold the arm still; the operator's are flagged
    rows = cols["episode_index"] == 0
    action, flag = cols["action"][rows], cols["intervention"][rows].reshape(-1)
    bad = bad_frames(frozen, int(rows.sum()), FPS)
    first, last = np.flatnonzero(bad)[[0, -1]]
    # a frame is bad if its control steps overlap [freeze start, takeover); the takeover starts
    # on a frame
    assert (first, last + 1) == (int(np.floor(m["start_s"] * FPS)), round(t0 * FPS))
    held = action[first + 1 : last + 1]
    assert np.abs(held - held[0]).max() < 0.01  # rad; a carry moves the joints by tenths
    assert np.abs(action[last + 1 + 4] - held[0]).max() > 0.05  # the operator's carry, 2 s on
    assert not flag[bad].any() and flag[last + 1] and flag.sum() == round((t1 - t0) * FPS)
    # the trials' deadlock measure sees the freeze: still from shortly after the lift (the arm
    # settles) to the takeover; the clean episode's longest pause is far shorter
    q = cols["observation.state"][rows][:, ARM_JOINTS]
    still = still_after(list(q), frozen["stage_times"][1], 1 / FPS)
    assert p["takeover"]["reaction_s"] - 1.0 <= still <= t0 - m["start_s"]
    q = cols["observation.state"][~rows][:, ARM_JOINTS]
    assert still_after(list(q), clean["stage_times"][1], 1 / FPS) < 3.0
    # outside the region: a clean rollout the operator never touched
    assert clean["plan"]["perturbations"] == [] and clean["takeovers"] == []
    assert clean["outcome"] == "success" and not cols["intervention"][~rows].any()


def test_the_freeze_kind_is_refused_for_the_insertion(tmp_path):
    from typer.testing import CliRunner

    from vfjax.cli import app

    out = tmp_path / "x"
    args = ["sim", "--task", "insertion", "--mix", "freeze=1", "--out", str(out)]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2 and "freeze kind is defined for transfer-cube only" in res.output
    assert not out.exists()
