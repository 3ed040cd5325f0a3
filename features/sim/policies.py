"""Scripted waypoint policies for the two ALOHA tasks, and the perturbations that make them fail.

A script is a generator: it reads the live scene through a `World` (object positions, what each
gripper holds) and yields `Move`s, end-effector targets that both arms reach linearly over a
duration. Waypoints are computed from the object poses like the ACT repository's
`scripted_policy.py` (same grasp heights and gripper orientations), with slower motions, a lift to
check each grasp, and the closed-loop branches the episode kinds need: re-grasping after a miss,
an operator who takes over and hands back, and perturbations (grasp offsets, early gripper
release, pushes on an object, stalls, a long freeze after the lift, drift) whose outcome the
physics decides.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Protocol

import numpy as np

ARMS = ("left", "right")


def axis_quat(axis, degrees: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    half = np.deg2rad(degrees) / 2
    return np.concatenate([[np.cos(half)], np.sin(half) * axis / np.linalg.norm(axis)])


# Gripper orientations of ACT's scripted policies (the start orientation is the identity).
Q_ID = np.array([1.0, 0.0, 0.0, 0.0])
Q_RIGHT_PICK = axis_quat([0, 1, 0], -60)  # right gripper tilted down towards the table
Q_LEFT_PICK = axis_quat([0, 1, 0], 60)
Q_LEFT_MEET = axis_quat([1, 0, 0], 90)  # left gripper rolled to take the cube from the right


@dataclass(frozen=True)
class Pose:
    """An end-effector target: mocap position and orientation, gripper 0 (closed) to 1 (open)."""

    xyz: np.ndarray
    quat: np.ndarray
    grip: float

    def moved(self, dxyz) -> Pose:
        return replace(self, xyz=self.xyz + np.asarray(dxyz, dtype=np.float64))

    def gripped(self, grip: float) -> Pose:
        return replace(self, grip=float(grip))


def lerp_pose(a: Pose, b: Pose, u: float) -> Pose:
    q = a.quat + (b.quat - a.quat) * u
    return Pose(a.xyz + (b.xyz - a.xyz) * u, q / np.linalg.norm(q), a.grip + (b.grip - a.grip) * u)


@dataclass(frozen=True)
class Move:
    """Both arms go from their current targets to these over duration_s (None holds an arm)."""

    duration_s: float
    left: Pose | None = None
    right: Pose | None = None
    tag: str = ""  # what the motion is, for the record
    operator: bool = False  # commanded by the scripted operator (a takeover), not the policy
    smooth: bool = False  # minimum-jerk timing, as a person teleoperating moves
    push: tuple[int, tuple[float, float, float]] | None = None  # (object, force in N) meanwhile


class World(Protocol):
    """What a script may read of the scene it drives."""

    step: int  # control steps done so far
    left: Pose  # current targets
    right: Pose

    def object_pos(self, i: int) -> np.ndarray: ...

    def holding(self, arm: str, i: int) -> bool: ...  # touching it, and it is off the table

    def touching(self, arm: str, i: int) -> bool: ...

    def note(self, event: str, **info) -> None: ...


# ---------------------------------------------------------------- perturbations of one episode


@dataclass(frozen=True)
class Takeover:
    """A scripted operator takes over `reaction_s` after the mistake is evident, repairs it and
    hands back to the policy."""

    reaction_s: float


@dataclass(frozen=True)
class GraspMiss:
    """The arm's grasp pose is off by `offset` (m) on the first `attempts` tries; None: every try
    (the policy never stops missing). With a takeover the operator re-grasps instead."""

    arm: str
    offset: tuple[float, float, float]
    attempts: int | None = 1
    takeover: Takeover | None = None


@dataclass(frozen=True)
class EarlyRelease:
    """The gripper opens during the carry, at fraction `at` of it."""

    arm: str
    at: float


@dataclass(frozen=True)
class Push:
    """A push on a held object during the carry (fraction `at`), for `duration_s`."""

    obj: int
    force: tuple[float, float, float]
    at: float
    duration_s: float = 0.1


@dataclass(frozen=True)
class HandoverMiss:
    """transfer-cube: the left gripper closes `offset` away from the cube at the handover."""

    offset: tuple[float, float, float]


@dataclass(frozen=True)
class Misalign:
    """insertion: the peg is carried `offset` away from the socket's axis."""

    offset: tuple[float, float, float]


@dataclass(frozen=True)
class Stall:
    """The policy freezes, part way through the first approach to the objects (phase
    "approach") or at the start of the carry ("carry"); the operator finishes that motion."""

    takeover: Takeover
    phase: str = "carry"


@dataclass(frozen=True)
class Freeze:
    """The policy freezes after the lift, before the carry, for `takeover.reaction_s` (5 to 7 s,
    far longer than a Stall's 0.8 to 2 s and than a 1 s action chunk); then the operator carries
    the cube to the handover and hands back. The episode kind draws it only when the cube starts
    in one region of the workspace (episodes.FREEZE_REGION_X), so the mistake is systematic: a
    policy that imitates it freezes at the same states, and a state-only one deadlocks there."""

    takeover: Takeover


@dataclass(frozen=True)
class Drift:
    """The policy heads `offset` away from its target until the operator corrects it: during the
    first approach to the objects (phase "approach") or the carry ("carry")."""

    offset: tuple[float, float, float]
    takeover: Takeover
    phase: str = "carry"


@dataclass(frozen=True)
class SlowDrift:
    """A mistake that develops over seconds: `onset_s` into the first approach to the objects
    (phase "approach") or the carry ("carry"), the arm starts creeping off its path, by an offset
    that grows smoothly from nothing to `offset` (m) over `grow_s` and then stays. It is evident
    half way through (the offset then half its size); `takeover.reaction_s` later the operator
    takes over, brings the arm back to the motion's target and hands back."""

    offset: tuple[float, float, float]
    grow_s: float
    onset_s: float
    takeover: Takeover
    phase: str = "carry"


@dataclass(frozen=True)
class SlowStall:
    """A hesitation that develops over seconds: `onset_s` into the motion (phases as SlowDrift),
    the policy's pace dies away, linearly to a standstill over `grow_s`. It is evident half way
    (at half pace); `takeover.reaction_s` later the operator takes over and finishes the motion."""

    grow_s: float
    onset_s: float
    takeover: Takeover
    phase: str = "carry"


Perturbation = (
    GraspMiss
    | EarlyRelease
    | Push
    | HandoverMiss
    | Misalign
    | Stall
    | Freeze
    | Drift
    | SlowDrift
    | SlowStall
)


@dataclass(frozen=True)
class Plan:
    """Everything that decides one episode: the object poses, the motion style, the perturbations
    and the time limit. Running a plan twice gives the same episode."""

    task: str
    objects: np.ndarray  # initial object poses, 7 per object
    perturbations: tuple[Perturbation, ...] = ()
    expert: bool = False  # teleoperated style: smooth, varied speed, small hand jitter
    style_seed: int = 0  # the expert's speed and jitter
    max_s: float = 30.0

    def find(self, cls, **match):
        for p in self.perturbations:
            if isinstance(p, cls) and all(getattr(p, k) == v for k, v in match.items()):
                return p
        return None

    def clean(self) -> Plan:
        """The same episode without its perturbations: the counterfactual the failure times are
        checked against."""
        return replace(self, perturbations=())


# ----------------------------------------------------------------------------- the scripts


@dataclass
class _Style:
    """Durations and interpolation of the policy's moves; an expert varies both."""

    plan: Plan
    rng: np.random.Generator = field(init=False)

    def __post_init__(self):
        self.rng = np.random.default_rng(self.plan.style_seed)

    def move(self, duration_s: float, exact: bool = False, **kw) -> Move:
        """A policy move; an expert's lasts 0.95 to 1.3 times as long and ends a few mm off,
        unless `exact` (a move whose pace and pose the physics needs)."""
        if exact or not self.plan.expert:
            return Move(duration_s, **kw)
        factor = float(self.rng.uniform(0.95, 1.3))
        for arm in ARMS:
            pose = kw.get(arm)
            if pose is not None:  # a hand's few millimetres of imprecision
                kw[arm] = pose.moved(self.rng.uniform(-0.002, 0.002, 3))
        return Move(round(duration_s * factor, 2), smooth=True, **kw)


def _operator(duration_s: float, frame_steps: int, **kw) -> Move:
    """An operator move: smooth, like a person's, and lasting whole dataset frames so that the
    takeover flag starts and ends on a frame."""
    frame_s = frame_steps * 0.02
    return Move(max(1, round(duration_s / frame_s)) * frame_s, operator=True, smooth=True, **kw)


def _align_to_frame(world: World, frame_steps: int) -> Iterator[Move]:
    """Hold until the next dataset frame, so an operator segment starts on one."""
    wait = -world.step % frame_steps
    if wait:
        yield Move(wait * 0.02, tag="hold")


def _slow_trouble(plan: Plan, phase: str) -> SlowDrift | SlowStall | None:
    return plan.find(SlowDrift, phase=phase) or plan.find(SlowStall, phase=phase)


def _developing(
    world: World,
    trouble: SlowDrift | SlowStall,
    targets: dict[str, Pose],
    duration_s: float,
    operator_s: float,
    frame_steps: int,
    others: dict[str, Pose] | None = None,
) -> Iterator[Move]:
    """A motion of the arms in `targets` (and `others`, unperturbed) over `duration_s`, in whole
    frames, along which `trouble` develops from its onset; then the operator's takeover: it moves
    the arms to `targets` over `operator_s` and hands back. Notes the onset ("slow-drift" or
    "slow-stall") at the frame it starts, then "takeover" and "handback"."""
    frame_s = frame_steps * 0.02
    start = {a: getattr(world, a) for a in (*targets, *(others or {}))}
    goal = {**targets, **(others or {})}
    drift = isinstance(trouble, SlowDrift)
    onset = max(1, round(trouble.onset_s / frame_s))  # in frames from the motion's start
    take = onset * frame_s + trouble.grow_s / 2 + trouble.takeover.reaction_s
    progress, t, k = 0.0, 0.0, 0  # fraction of the motion done, time, frames
    while t < take - 1e-9:
        if k == onset:
            world.note("slow-drift" if drift else "slow-stall")
        u = max(0.0, (t + frame_s / 2 - onset * frame_s) / trouble.grow_s)  # mid-frame
        pace = 1.0 if drift or k < onset else max(0.0, 1.0 - u)
        progress = min(1.0, progress + pace * frame_s / duration_s)
        k, t = k + 1, (k + 1) * frame_s
        g = min(1.0, max(0.0, (t - onset * frame_s) / trouble.grow_s)) if drift else 0.0
        off = np.asarray(trouble.offset) * (3 * g**2 - 2 * g**3) if drift else np.zeros(3)
        poses = {a: lerp_pose(start[a], goal[a], progress) for a in goal}
        poses.update({a: poses[a].moved(off) for a in targets})
        yield Move(frame_s, **poses, tag="developing")
    yield from _align_to_frame(world, frame_steps)
    world.note("takeover")
    yield _operator(operator_s, frame_steps, **goal)
    world.note("handback")


# ACT's grasp heights are relative to the height objects are spawned at (they then settle on the
# table), so grasps aim at this height whatever the object's current z.
SPAWN_Z = 0.05


@dataclass(frozen=True)
class Grasp:
    """One arm's grasp: the object, gripper orientation and height (ACT's), whether the policy
    checks it by lifting (else by touch, with the object left on the table), and how long closing
    and then waiting take."""

    obj: int
    quat: np.ndarray
    dz: float
    lift: bool
    approach_s: float = 4.5  # the first approach, from the start pose
    hover_s: float = 0.0  # above the object, before descending
    descend_s: float = 2.0
    close_s: float = 1.5
    settle_s: float = 0.5


def _grasp_pose(world: World, g: Grasp, offset) -> Pose:
    p = world.object_pos(g.obj)
    return Pose(np.array([p[0], p[1], SPAWN_Z + g.dz]) + np.asarray(offset), g.quat, 1.0)


def _grasped(world: World, arm: str, g: Grasp) -> bool:
    return world.holding(arm, g.obj) if g.lift else world.touching(arm, g.obj)


def _grasp(
    world: World,
    style: _Style,
    plan: Plan,
    arms: dict[str, tuple[Grasp, tuple]],
    first: bool,
    frame_steps: int,
    others: dict[str, Pose] | None = None,
) -> Iterator[Move]:
    """Approach from above, descend, close and check the grasp, for one or both arms at once.
    arms: arm -> (grasp, pose offset); the arms share the first one's timing."""
    at = {arm: _grasp_pose(world, g, off) for arm, (g, off) in arms.items()}
    g0 = next(iter(arms.values()))[0]
    above = {a: p.moved([0, 0, 0.08]) for a, p in at.items()}
    trouble = (
        (plan.find(Drift, phase="approach") or plan.find(Stall, phase="approach"))
        if first
        else None
    )
    slow = _slow_trouble(plan, "approach") if first else None
    if slow is not None:
        yield from _developing(
            world, slow, above, g0.approach_s, g0.approach_s * 0.5, frame_steps, others
        )
    elif trouble is None:
        yield style.move(g0.approach_s if first else 2.0, **above, **(others or {}))
    else:  # about 2 s of approach, heading the wrong way (drift) or not, then the operator
        start = {a: getattr(world, a) for a in above}
        u = min(0.6, 2.0 / g0.approach_s)
        off = trouble.offset if isinstance(trouble, Drift) else (0.0, 0.0, 0.0)
        if isinstance(trouble, Drift):
            world.note("drift")
        part = {a: lerp_pose(start[a], p.moved(off), u) for a, p in above.items()}
        yield style.move(g0.approach_s * u, **part, **(others or {}))
        if isinstance(trouble, Stall):
            world.note("stall")
        yield Move(trouble.takeover.reaction_s, tag="hesitate")
        yield from _align_to_frame(world, frame_steps)
        world.note("takeover")
        yield _operator(g0.approach_s * 0.5, frame_steps, **above)
        world.note("handback")
    if g0.hover_s:
        yield style.move(g0.hover_s, tag="hover")
    # The grasp itself keeps its pace and pose even for an expert: how long an object is
    # squeezed on the table changes how it sits in the gripper (see insertion()).
    yield style.move(g0.descend_s, exact=True, **at, tag="descend")
    for arm, (g, _) in arms.items():
        world.note("close", arm=arm, obj=g.obj)
    yield style.move(
        g0.close_s, exact=True, **{a: p.gripped(0) for a, p in at.items()}, tag="close"
    )
    if g0.settle_s:
        yield style.move(g0.settle_s, exact=True, tag="settle")
    lifted = {a: p.moved([0, 0, 0.07]).gripped(0) for a, p in at.items() if arms[a][0].lift}
    if lifted:
        yield style.move(1.5, exact=True, **lifted, tag="lift")
    for arm, (g, _) in arms.items():
        world.note("check", arm=arm, obj=g.obj, by="lift" if g.lift else "touch")


def _grasp_until_held(
    world: World,
    style: _Style,
    plan: Plan,
    arms: dict[str, Grasp],
    frame_steps: int,
    others: dict[str, Pose],
    together: bool = False,
) -> Iterator[Move]:
    """Grasp with every arm in `arms`, re-grasping an arm that missed, until all hold. With
    `together`, a miss of either arm makes both re-grasp, so that neither object stays squeezed
    on the table while the other arm tries again (the insertion then misses the pin)."""
    tries = dict.fromkeys(arms, 0)
    pending = dict(arms)
    first = True
    while pending:
        spec = {}
        for arm, g in pending.items():
            miss = plan.find(GraspMiss, arm=arm)
            off = np.zeros(3)
            if miss is not None and (miss.attempts is None or tries[arm] < miss.attempts):
                off = np.asarray(miss.offset)
                if miss.attempts is None:  # a stuck policy misses a little differently each time
                    off = off * (1.0 + 0.1 * ((tries[arm] % 3) - 1))
            spec[arm] = (g, tuple(off))
            tries[arm] += 1
        if first:
            yield from _grasp(world, style, plan, spec, True, frame_steps, others)
            first = False
        else:  # re-open where the last attempt ended, then a fresh approach from above
            yield style.move(1.0, **{a: getattr(world, a).gripped(1) for a in spec}, tag="reopen")
            yield from _grasp(world, style, plan, spec, False, frame_steps)
        missed = {a: pending[a] for a in spec if not _grasped(world, a, pending[a])}
        if missed:  # the policy's own judgement, which the recorded physics may not share
            world.note("regrasp", arms=tuple(missed))
        rescue = [
            m
            for a in missed
            if (m := plan.find(GraspMiss, arm=a)) is not None
            and m.takeover is not None
            and tries[a] == 1
        ]
        if rescue:
            fix = dict(arms) if together else {m.arm: missed[m.arm] for m in rescue}
            yield from _operator_grasp(world, rescue[0].takeover, fix, frame_steps)
            missed = {a: g for a, g in missed.items() if not _grasped(world, a, g)}
        pending = dict(arms) if together and missed else missed


def _operator_grasp(
    world: World, takeover: Takeover, arms: dict[str, Grasp], frame_steps: int
) -> Iterator[Move]:
    """The operator sees the empty gripper, takes over and grasps with `arms` properly."""
    yield Move(takeover.reaction_s, tag="hesitate")
    yield from _align_to_frame(world, frame_steps)
    world.note("takeover", arms=tuple(arms))
    yield _operator(1.0, frame_steps, **{a: getattr(world, a).gripped(1) for a in arms})
    at = {a: _grasp_pose(world, g, (0, 0, 0)) for a, g in arms.items()}
    g0 = next(iter(arms.values()))
    yield _operator(2.5, frame_steps, **{a: p.moved([0, 0, 0.08]) for a, p in at.items()})
    yield _operator(g0.descend_s, frame_steps, **at)
    yield _operator(g0.close_s, frame_steps, **{a: p.gripped(0) for a, p in at.items()})
    if g0.settle_s:
        yield _operator(g0.settle_s, frame_steps)
    lifted = {a: p.moved([0, 0, 0.07]).gripped(0) for a, p in at.items() if arms[a].lift}
    if lifted:
        yield _operator(1.5, frame_steps, **lifted)
    for a, g in arms.items():
        world.note("check", arm=a, obj=g.obj, by="lift" if g.lift else "touch")
    world.note("handback")


def _carry(
    world: World,
    style: _Style,
    plan: Plan,
    targets: dict[str, Pose],
    duration_s: float,
    held: dict[str, int],
    frame_steps: int,
    perturbed_by: tuple[type, ...],
) -> Iterator[Move]:
    """Carry what the arms hold to `targets`, applying the plan's perturbations of the types in
    `perturbed_by` on the way."""
    start = {a: getattr(world, a) for a in targets}
    slow = _slow_trouble(plan, "carry")
    if slow is not None and isinstance(slow, perturbed_by):
        yield from _developing(world, slow, targets, duration_s, duration_s, frame_steps)
        return
    freeze = plan.find(Freeze) if Freeze in perturbed_by else None
    if freeze is not None:  # motionless, holding the lifted cube, until the operator acts
        world.note("freeze")
        yield Move(freeze.takeover.reaction_s, tag="freeze")
        yield from _align_to_frame(world, frame_steps)
        world.note("takeover")
        yield _operator(duration_s * 1.2, frame_steps, **targets)
        world.note("handback")
        return
    stall = plan.find(Stall, phase="carry") if Stall in perturbed_by else None
    if stall is not None:
        world.note("stall")
        yield Move(stall.takeover.reaction_s, tag="stall")
        yield from _align_to_frame(world, frame_steps)
        world.note("takeover")
        yield _operator(duration_s * 1.2, frame_steps, **targets)
        world.note("handback")
        return
    drift = plan.find(Drift, phase="carry") if Drift in perturbed_by else None
    if drift is not None:  # heads for the wrong place until the operator steps in
        world.note("drift")
        wrong = {a: p.moved(drift.offset) for a, p in targets.items()}
        yield style.move(duration_s * 0.6, **{a: lerp_pose(start[a], wrong[a], 0.6) for a in wrong})
        yield Move(drift.takeover.reaction_s, tag="hesitate")
        yield from _align_to_frame(world, frame_steps)
        world.note("takeover")
        yield _operator(duration_s, frame_steps, **targets)
        world.note("handback")
        return
    cuts = []  # (fraction of the carry, perturbation)
    for p in plan.perturbations:
        if not isinstance(p, perturbed_by):
            continue
        if (isinstance(p, EarlyRelease) and p.arm in held) or (
            isinstance(p, Push) and p.obj in held.values()
        ):
            cuts.append((p.at, p))
    done = 0.0
    for at, p in sorted(cuts, key=lambda c: c[0]):
        mid = {a: lerp_pose(start[a], targets[a], at) for a in targets}
        yield style.move(duration_s * (at - done), exact=True, **mid)
        done = at
        if isinstance(p, EarlyRelease):
            world.note("release", arm=p.arm, obj=held[p.arm])
            # A glitch in the gripper command: it opens for a moment, then follows the plan again.
            yield Move(0.4, **{p.arm: getattr(world, p.arm).gripped(1)}, tag="release")
            yield Move(0.4, **{p.arm: getattr(world, p.arm).gripped(0)}, tag="reclose")
        else:
            world.note("push", obj=p.obj)
            yield Move(p.duration_s, push=(p.obj, p.force), tag="push")
    yield style.move(duration_s * (1.0 - done), exact=True, **targets)


def transfer_cube(world: World, plan: Plan, frame_steps: int = 5) -> Iterator[Move]:
    """The right arm picks the cube and hands it to the left arm (ACT's PickAndTransferPolicy)."""
    style = _Style(plan)
    meet = np.array([0.0, 0.5, 0.25])
    left_wait = Pose(meet + np.array([-0.1, 0, -0.02]), Q_LEFT_MEET, 1.0)
    yield style.move(1.0, tag="start")
    yield from _grasp_until_held(
        world,
        style,
        plan,
        {"right": Grasp(0, Q_RIGHT_PICK, -0.015, lift=True)},
        frame_steps,
        {"left": left_wait},
    )
    right_meet = Pose(meet, Q_RIGHT_PICK, 0.0)
    yield from _carry(
        world,
        style,
        plan,
        {"right": right_meet.moved([0.05, 0, 0])},
        3.0,
        {"right": 0},
        frame_steps,
        (Stall, Freeze, Drift, EarlyRelease, Push, SlowDrift, SlowStall),
    )
    yield style.move(1.5, right=right_meet, tag="meet")
    miss = plan.find(HandoverMiss)
    offset = np.asarray(miss.offset) if miss is not None else np.zeros(3)
    left_take = Pose(meet + np.array([0.02, 0, -0.02]) + offset, Q_LEFT_MEET, 1.0)
    yield style.move(3.0, left=left_take, tag="reach")
    world.note("close", arm="left", obj=0)
    yield style.move(1.5, left=left_take.gripped(0), tag="close")
    world.note("check", arm="left", obj=0, by="touch")
    yield style.move(1.5, right=right_meet.gripped(1), tag="release")
    yield style.move(
        2.0,
        left=Pose(meet + np.array([-0.1, 0, -0.02]), Q_ID, 0.0),
        right=right_meet.moved([0.1, 0, 0]).gripped(1),
        tag="retreat",
    )
    yield style.move(1.0, tag="dwell")


def insertion(world: World, plan: Plan, frame_steps: int = 5) -> Iterator[Move]:
    """The left arm picks the socket, the right the peg, and they meet to insert it (ACT's
    InsertionPolicy).

    Everything after the grasps keeps ACT's pace: held in the air, the socket slips in the left
    gripper (about 4 mm/s; its walls are thin and the finger force small), and a slower carry of
    the peg leaves it touching the socket's rim instead of the pin. The slower, checked grasps,
    with the objects still on the table, make the episode long enough.
    """
    style = _Style(plan)
    meet = np.array([0.0, 0.5, 0.15])
    lift_right = 0.00715  # ACT's height correction of the right arm
    yield style.move(5.5, tag="start")
    yield from _grasp_until_held(
        world,
        style,
        plan,
        {
            # ACT's quick close and no wait: objects squeezed on the table for long shift in the
            # grasp, and the insertion then misses the pin (measured: 26/30 with 2 s + 1.5 s).
            "left": Grasp(1, Q_LEFT_PICK, -0.03, False, 7.0, 2.0, 3.0, 1.0, 0.0),
            "right": Grasp(0, Q_RIGHT_PICK, -0.03, False, 7.0, 2.0, 3.0, 1.0, 0.0),
        },
        frame_steps,
        {},
        together=True,
    )
    mis = plan.find(Misalign)
    offset = np.asarray(mis.offset) if mis is not None else np.zeros(3)
    left_pre = Pose(meet + np.array([-0.1, 0, 0]), Q_LEFT_PICK, 0.0)
    right_pre = Pose(meet + np.array([0.1, 0, lift_right]) + offset, Q_RIGHT_PICK, 0.0)
    yield from _carry(
        world,
        style,
        plan,
        {"left": left_pre, "right": right_pre},
        1.3,
        {"left": 1, "right": 0},
        frame_steps,
        (Stall, Drift, EarlyRelease, Push, SlowDrift, SlowStall),
    )
    world.note("aligned")
    # Each arm goes 5.5 cm in, where ACT's goes 5: at 5 the peg's tip ends about 1 mm from the
    # pin and the episode fails on a fraction of seeds (measured 18/20; 20/20 at 5.5).
    yield style.move(
        1.1,
        exact=True,
        left=left_pre.moved([0.055, 0, 0]),
        right=right_pre.moved([-0.055, 0, 0]),
        tag="insert",
    )
    yield style.move(1.2, exact=True, tag="hold")


SCRIPTS = {"transfer-cube": transfer_cube, "insertion": insertion}
