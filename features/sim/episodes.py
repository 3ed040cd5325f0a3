"""Episode kinds: what each is for, how its plan is drawn, and running one through the physics.

The kinds reproduce the paper's four rollout signatures plus its teleoperated demonstrations and
human-in-the-loop takeovers. A kind only chooses perturbations; whether the episode then fails,
and when, is what the physics does with them (truth.py reads it back).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from features.sim import physics, scene, truth
from features.sim.policies import (
    Drift,
    EarlyRelease,
    Freeze,
    GraspMiss,
    HandoverMiss,
    Misalign,
    Plan,
    Push,
    SlowDrift,
    SlowStall,
    Stall,
    Takeover,
)


@dataclass(frozen=True)
class Kind:
    name: str
    source: str  # the dataset's source tag: expert (teleoperated style), rollout, hil
    signature: str  # what it stands for


KINDS: dict[str, Kind] = {
    k.name: k
    for k in (
        Kind("expert", "expert", "teleoperated-style demonstration: smooth, varied pace"),
        Kind("clean", "rollout", "clean success"),
        Kind("retry", "rollout", "success with retry: a grasp misses, the policy re-grasps"),
        Kind("collapse", "rollout", "early collapse: the object is dropped or knocked away"),
        Kind("stuck", "rollout", "stuck: the gripper keeps missing until the time limit"),
        Kind("takeover", "hil", "an operator takes over after a mistake and hands back"),
        # Not in DEFAULT_MIX: a HIL set like the paper's, whose takeovers repair mistakes of kinds
        # no rollout kind annotates, which develop over seconds before the operator acts.
        Kind(
            "slow-takeover",
            "hil",
            "an operator takes over from a slow drift or hesitation and hands back",
        ),
        # Not in DEFAULT_MIX: a systematic, harmful mistake (docs/sim.md). Where the cube starts
        # in the freeze region the policy freezes after the lift for 5 to 7 s and the operator
        # carries it; elsewhere the episode is a clean rollout the operator had no need to touch.
        Kind(
            "freeze",
            "hil",
            "where the cube starts at x >= 0.10 m the policy freezes after the lift; "
            "an operator carries it to the handover and hands back",
        ),
    )
}
# The freeze kind's trigger: the cube's initial x (m) at least this (half of its 0 to 0.2 range).
FREEZE_REGION_X = 0.10
FREEZE_S = (5.0, 7.0)  # how long the policy stays frozen before the operator takes over
DEFAULT_MIX = {"expert": 2, "clean": 2, "retry": 2, "collapse": 2, "stuck": 1, "takeover": 2}
MAX_S = 36.0  # the time limit: a stuck episode runs this long


def parse_mix(text: str) -> dict[str, float]:
    """ "expert=2,clean=2,..." -> weights; a kind left out gets 0."""
    mix: dict[str, float] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, sep, weight = part.partition("=")
        name = name.strip()
        if not sep or name not in KINDS:
            raise ValueError(
                f"bad mix entry {part!r}: write kind=weight with kinds {', '.join(KINDS)}"
            )
        try:
            w = float(weight)
        except ValueError:
            raise ValueError(f"bad mix entry {part!r}: weight {weight!r} is not a number") from None
        if w < 0:
            raise ValueError(f"bad mix entry {part!r}: weight must be >= 0")
        mix[name] = w
    if sum(mix.values()) <= 0:
        raise ValueError(f"mix {text!r} gives no kind a positive weight")
    return mix


def assign_kinds(n: int, mix: dict[str, float], rng: np.random.Generator) -> list[str]:
    """n kinds in the mix's proportions (largest remainder), in a seeded random order."""
    total = sum(mix.values())
    exact = {k: n * w / total for k, w in mix.items()}
    counts = {k: int(np.floor(x)) for k, x in exact.items()}
    by_remainder = sorted(exact, key=lambda k: (counts[k] - exact[k], list(KINDS).index(k)))
    for k in by_remainder[: n - sum(counts.values())]:
        counts[k] += 1
    kinds = [k for k in KINDS for _ in range(counts.get(k, 0))]
    return [kinds[i] for i in rng.permutation(n)]


def _u(rng, lo, hi) -> float:
    return round(float(rng.uniform(lo, hi)), 3)


def _miss_offset(task: str, arm: str, rng) -> tuple[float, float, float]:
    # The gripper closes above the object (a grasp offset in z). Measured: 3 cm clears the cube
    # and the peg; the socket's walls are 4 cm tall, so its miss needs 6 cm.
    dz = _u(rng, 0.065, 0.08) if (task == "insertion" and arm == "left") else _u(rng, 0.035, 0.05)
    return (_u(rng, -0.005, 0.005), 0.0, dz)


def _sign(rng) -> float:
    return float(rng.choice([-1.0, 1.0]))


def _takeover(rng) -> Takeover:
    return Takeover(reaction_s=_u(rng, 0.8, 2.0))


def freeze_region(objects: np.ndarray) -> bool:
    """Whether a transfer-cube episode starting from these object poses is in the freeze kind's
    region (the cube's initial x >= FREEZE_REGION_X)."""
    return bool(objects[0] >= FREEZE_REGION_X - 1e-12)


def perturbations(
    task: str, kind: str, rng: np.random.Generator, objects: np.ndarray | None = None
) -> tuple:
    """Draw the perturbations of one episode of `kind`; `objects` (the plan's initial object
    poses) decides those that depend on where the objects start (the freeze kind's)."""
    arms = ("right",) if task == "transfer-cube" else ("left", "right")
    if kind in ("expert", "clean"):
        return ()
    if kind == "retry":
        arm = arms[rng.integers(len(arms))]
        return (GraspMiss(arm, _miss_offset(task, arm, rng), attempts=1),)
    if kind == "stuck":
        arm = arms[rng.integers(len(arms))]
        return (GraspMiss(arm, _miss_offset(task, arm, rng), attempts=None),)
    if kind == "collapse":
        way = int(rng.integers(3))
        if way == 0:  # early gripper release while carrying
            arm = "right" if task == "transfer-cube" else arms[rng.integers(2)]
            return (EarlyRelease(arm, at=_u(rng, 0.3, 0.8)),)
        if way == 1:  # a knock on the held object: 15 to 25 N for 0.1 s, down or lengthwise
            # (along the fingers' closing axis, the finger force resists it: it rarely dislodges)
            obj = 0 if task == "transfer-cube" else int(rng.integers(2))
            f = _u(rng, 15.0, 25.0)
            force = (0.0, 0.0, -f) if rng.random() < 0.5 else (f * _sign(rng), 0.0, 0.0)
            return (Push(obj, force, at=_u(rng, 0.3, 0.8)),)
        if task == "transfer-cube":  # the left gripper closes beside the cube at the handover
            return (HandoverMiss((0.0, _u(rng, 0.05, 0.07) * _sign(rng), 0.0)),)
        dy, dz = (_u(rng, 0.025, 0.04) * _sign(rng) for _ in range(2))
        return (Misalign((0.0, dy, 0.0) if rng.random() < 0.5 else (0.0, 0.0, dz)),)
    if kind == "takeover":
        # Stalls and drift: on the cube's carry; for the insertion, whose carry must keep ACT's
        # pace (policies.insertion), on the first approach to the objects.
        phase = "carry" if task == "transfer-cube" else "approach"
        way = int(rng.integers(3))
        if way == 1:
            return (Stall(_takeover(rng), phase),)
        if way == 2:
            off = (0.0, _u(rng, 0.05, 0.08) * _sign(rng), _u(rng, -0.06, -0.03))
            return (Drift(off, _takeover(rng), phase),)
        arm = arms[rng.integers(len(arms))]
        miss = GraspMiss(arm, _miss_offset(task, arm, rng), 1, _takeover(rng))
        # Some cube episodes need the operator twice: a missed grasp, then a stall in the carry.
        if task == "transfer-cube" and rng.random() < 0.4:
            return (miss, Stall(_takeover(rng), "carry"))
        return (miss,)
    if kind == "slow-takeover":
        # Where the plain takeover's stalls and drift are (the cube's carry, the insertion's
        # first approach), something that develops over 2 to 4 s and is evident half way; the
        # operator reacts 1.5 to 3.5 s after that.
        phase = "carry" if task == "transfer-cube" else "approach"
        onset = _u(rng, 0.2, 0.6) if phase == "carry" else _u(rng, 1.0, 2.5)
        grow, takeover = _u(rng, 2.0, 4.0), Takeover(reaction_s=_u(rng, 1.5, 3.5))
        if rng.random() < 0.5:
            off = (0.0, _u(rng, 0.05, 0.08) * _sign(rng), _u(rng, -0.03, 0.0))
            return (SlowDrift(off, grow, onset, takeover, phase),)
        return (SlowStall(grow, onset, takeover, phase),)
    if kind == "freeze":
        if task != "transfer-cube":
            raise ValueError("the freeze kind is defined for transfer-cube only")
        if objects is None:
            raise ValueError("the freeze kind needs the plan's object poses")
        # drawn wherever the cube is, so that the rest of the stream does not depend on it
        frozen = Takeover(reaction_s=_u(rng, *FREEZE_S))
        return (Freeze(frozen),) if freeze_region(objects) else ()
    raise ValueError(f"unknown episode kind {kind!r} (known: {', '.join(KINDS)})")


def episode_rng(seed: int, index: int) -> np.random.Generator:
    """Each episode's own random stream: the same (seed, index) draws the same episode whatever
    the other episodes are."""
    return np.random.default_rng(np.random.SeedSequence([seed, 0, index]))


def kinds_rng(seed: int) -> np.random.Generator:
    """The stream that orders the kinds of a set, apart from every episode's."""
    return np.random.default_rng(np.random.SeedSequence([seed, 1]))


def make_plan(task: str, kind: str, seed: int, index: int, max_s: float = MAX_S) -> Plan:
    rng = episode_rng(seed, index)
    spec = scene.get_task(task)
    objects = scene.sample_object_poses(spec, rng)
    return Plan(
        task=task,
        objects=objects,
        perturbations=perturbations(task, kind, rng, objects),
        expert=kind == "expert",
        style_seed=int(rng.integers(2**31)),
        max_s=max_s,
    )


@dataclass
class Episode:
    index: int
    kind: str
    plan: Plan
    fps: int
    state: np.ndarray  # [n, 14] float32
    action: np.ndarray  # [n, 14] float32
    reward: np.ndarray  # [n] float32: the debounced stage after the frame's control steps
    success: np.ndarray  # [n] bool
    intervention: np.ndarray  # [n] bool
    frames: list[dict[str, np.ndarray]]  # per frame, camera key -> image (empty if not rendered)
    truth: truth.Truth
    clean_stage_times: list[float | None] | None  # the unperturbed plan's, for a perturbed one
    physics_s: float
    render_s: float

    @property
    def n_frames(self) -> int:
        return len(self.state)

    @property
    def duration_s(self) -> float:
        return self.n_frames / self.fps

    @property
    def source(self) -> str:
        return KINDS[self.kind].source


def run_episode(
    sim: physics.Sim,
    kind: str,
    plan: Plan,
    index: int,
    match: Callable[[str], int],
    render: bool = True,
    counterfactual: bool = True,
) -> Episode:
    """Simulate one episode, rendering its kept frames if `render`.

    counterfactual: also run the plan without its perturbations (physics only) and keep when
    that clean episode reaches each stage; the failure-time rule is checked against it.
    """
    task, frame_steps = sim.task.name, sim.frame_steps
    t0, r0 = time.perf_counter(), sim.render_s
    ee = physics.run_policy(sim, plan)
    rp = physics.replay(sim, plan, ee, render=render)
    clean = None
    if counterfactual and plan.perturbations:
        cf = plan.clean()
        cf_reward = physics.replay(sim, cf, physics.run_policy(sim, cf)).reward
        clean = truth.stage_times(truth.stage_signal(cf_reward))
    stage = truth.stage_signal(rp.reward)
    last = np.arange(frame_steps - 1, len(stage), frame_steps)  # each frame's last control step
    reward = stage[last].astype(np.float32)
    render_s = sim.render_s - r0
    return Episode(
        index=index,
        kind=kind,
        plan=plan,
        fps=round(1 / (scene.DT * frame_steps)),
        state=rp.state.astype(np.float32),
        action=ee.actions[last].astype(np.float32),
        reward=reward,
        success=reward == truth.N_STAGES,
        intervention=ee.operator[::frame_steps].copy(),
        frames=rp.frames,
        truth=truth.episode_truth(task, plan, ee, rp, match, clean),
        clean_stage_times=clean,
        physics_s=time.perf_counter() - t0 - render_s,
        render_s=render_s,
    )
