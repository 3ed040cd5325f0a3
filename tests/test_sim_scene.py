"""The simulated ALOHA scene: MuJoCo 3 fixes, reward parity with gym-aloha, scripted success rates,
the stage-reward debouncing. Physics only (no rendering), so these are cheap."""

import numpy as np
import pytest

import features.sim  # noqa: F401  (before mujoco: it chooses headless GL)

pytest.importorskip("mujoco")
pytest.importorskip("gym_aloha")

import mujoco

from features.sim import episodes as E
from features.sim import physics, scene, truth
from features.sim.policies import Plan

TASKS = ("transfer-cube", "insertion")


def _success(sim: physics.Sim, plan: Plan) -> bool:
    rp = physics.replay(sim, plan, physics.run_policy(sim, plan))
    return truth.stage_signal(rp.reward).max() == truth.N_STAGES


def _clean_plans(task: str, n: int, seed: int = 100):
    return [E.make_plan(task, "clean", seed, i) for i in range(n)]


@pytest.mark.parametrize("task", TASKS)
def test_models_carry_the_mujoco3_fixes_and_cheap_render_settings(task):
    spec = scene.get_task(task)
    ee, joint = scene.load_model(spec, "ee"), scene.load_model(spec, "joint")
    multiccd = int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
    assert ee.opt.disableflags & multiccd and joint.opt.disableflags & multiccd
    welds = ee.eq_type == int(mujoco.mjtEq.mjEQ_WELD)
    assert welds.sum() == 2  # the two mocap welds
    np.testing.assert_array_equal(ee.eq_data[welds, 10], scene.WELD_TORQUESCALE)
    for m in (ee, joint):
        assert m.vis.quality.offsamples == 0 and not m.light_castshadow.any()
    raw = scene.load_model(spec, "ee", mujoco3_fixes=False)
    np.testing.assert_array_equal(raw.eq_data[welds, 10], 1.0)  # the scene file's own value
    assert not raw.opt.disableflags & multiccd


@pytest.mark.parametrize("task", TASKS)
def test_stage_reward_equals_gym_alohas_on_a_whole_episode(task):
    """The per-step reward (by geom id) against gym-aloha's own get_reward (by name, through
    dm_control), on the same physics states of a clean episode in the joint scene."""
    from dm_control import mujoco as dm
    from gym_aloha.tasks.sim import InsertionTask, TransferCubeTask

    spec = scene.get_task(task)
    sim = physics.Sim(spec, 5, None)
    plan = _clean_plans(task, 1)[0]
    ee = physics.run_policy(sim, plan)
    phys = dm.Physics.from_xml_path(str(scene.assets_dir() / spec.joint_xml))
    model, data = phys.model.ptr, phys.data.ptr
    scene.apply_settings(model)
    gym_task = TransferCubeTask() if task == "transfer-cube" else InsertionTask()
    ours = scene.StageReward(model, spec)
    data.qpos[:16] = scene.START_ARM_POSE
    data.ctrl[:] = scene.START_ARM_POSE
    for i, s in enumerate(scene.object_qpos_slices(model, spec)):
        data.qpos[s] = plan.objects[7 * i : 7 * i + 7]
    mujoco.mj_forward(model, data)
    seen = set()
    for action in ee.actions:
        data.ctrl[:] = scene.joint_ctrl(action)
        mujoco.mj_step(model, data, physics.SUBSTEPS)
        r = ours(data)
        assert r == gym_task.get_reward(phys)
        seen.add(r)
    assert {0, 1, 2, 4} <= seen  # 3 (left touching a cube on the table) needs a fumble


@pytest.mark.parametrize("task", TASKS)
def test_clean_scripted_episodes_succeed(task):
    """The short form of the success rate below: all of 6 clean plans (seed 100) succeed."""
    sim = physics.Sim(scene.get_task(task), 5, None)
    assert all(_success(sim, p) for p in _clean_plans(task, 6))


@pytest.mark.slow
@pytest.mark.long
@pytest.mark.parametrize("task", TASKS)
def test_clean_success_rate_over_30_seeds(task):
    """docs/sim.md reports it: 30/30 on either task with both fixes (measured; ENVIRONMENT.md
    measured 30/30 and 29/30 for ACT's own scripts with them).

    At least 29 of 30 (seed 200): an exact (Clopper-Pearson) one-sided 95% lower bound on the
    rate of 0.85. Its short form, in `make test`, is test_clean_scripted_episodes_succeed: all of
    6 (seed 100), a bound of 0.05 ** (1 / 6) = 0.61. A script failing one episode in three passes
    that with probability (2/3) ** 6 = 0.09 (0.35 were one failure of the 6 allowed, so none is);
    one at this form's floor of 29/30 with (29/30) ** 6 = 0.82 (those 6 plans succeed, measured)."""
    sim = physics.Sim(scene.get_task(task), 5, None)
    assert sum(_success(sim, p) for p in _clean_plans(task, 30, seed=200)) >= 29


# Without the two settings the insertion mostly fails (measured 2/30). The slower cube transfer of
# this project's script hides the rolled gripper (29/30 without them). Plans of seed 200: the long
# form allows 3 successes of 10 (exact one-sided 95% upper bound on the rate 0.61), the short form
# 1 of 4 (upper bound 0.75; measured: 1 of the 4, 1 of the 10). At the measured rate of 2/30 a draw
# of 4 plans passes with probability 0.98; were the fixes irrelevant to it (a rate of 29/30, as
# the cube's), with 1.4e-4.
@pytest.mark.slow
@pytest.mark.parametrize(
    ("n", "at_most"), [(4, 1), pytest.param(10, 3, marks=pytest.mark.long)], ids=["4", "10"]
)
def test_without_the_fixes_the_insertion_fails(n, at_most):
    raw = physics.Sim(scene.get_task("insertion"), 5, None, mujoco3_fixes=False)
    assert sum(_success(raw, p) for p in _clean_plans("insertion", n, seed=200)) <= at_most


def test_debounce_drops_blips_and_fills_short_gaps():
    enter, leave = 3, 5
    b = np.array([0, 1, 0, 0, 1, 1, 1, 1, 0, 0, 1, 1, 1, 0, 0, 0, 0, 0, 0, 1], dtype=bool)
    want = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0], dtype=bool)
    np.testing.assert_array_equal(truth.debounce(b, enter, leave), want)
    # a loss that lasts to the end, shorter than `leave`, is not a loss
    tail = np.array([1, 1, 1, 1, 0, 0], dtype=bool)
    assert truth.debounce(tail, enter, leave).all()


def test_stage_signal_follows_a_sustained_drop():
    steps = round(truth.LEAVE_S / scene.DT)
    r = np.array([0] * 10 + [1] * 20 + [2] * 50 + [0] * (steps + 10))
    s = truth.stage_signal(r)
    assert s.max() == 2 and s[-1] == 0 and s[79] == 2 and s[80] == 0  # backdated to the drop


def test_episode_rng_and_kind_assignment_are_deterministic():
    mix = E.parse_mix("clean=1,retry=1,stuck=0.5")
    a = E.assign_kinds(10, mix, E.kinds_rng(3))
    assert a == E.assign_kinds(10, mix, E.kinds_rng(3))
    assert sorted(a) == sorted(["clean"] * 4 + ["retry"] * 4 + ["stuck"] * 2)
    p, q = E.make_plan("insertion", "retry", 5, 7), E.make_plan("insertion", "retry", 5, 7)
    np.testing.assert_array_equal(p.objects, q.objects)
    assert p.perturbations == q.perturbations


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("clean", "kind=weight"),
        ("clean=x", "not a number"),
        ("bogus=1", "kinds"),
        ("clean=0", "positive"),
    ],
)
def test_parse_mix_names_the_problem(text, problem):
    with pytest.raises(ValueError, match=problem):
        E.parse_mix(text)
