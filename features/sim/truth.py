"""Ground truth of one simulated episode, read from the recorded (joint-scene) physics.

The plan says what was perturbed; the physics says whether it turned into a mistake and when:
a grasp is a miss if the replayed gripper does not hold (or touch) the object when the policy
checks it; a release or a push is a drop when the gripper stops touching the object; a mistake is
recovered when a later check finds the object grasped. Times are seconds from the episode start
(control steps of 20 ms), so they are exact to the 50 Hz physics, finer than the dataset frames.

Stage reward: gym-aloha's reward comes from one designated finger per arm, and its contacts
flicker. Measured on 30 clean episodes of each task: 15 to 35 drops per cube episode, 1 to 4
step blips of "lifted" while the gripper squeezes the cube on the table, and gaps of up to 63
steps (1.3 s) at the handover, when neither designated finger touches the cube that is held
throughout. `stage_signal` debounces it: a level counts once held for ENTER_S and is lost only
after LEAVE_S without it.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from features.sim import scene
from features.sim.physics import EEPass, Replay
from features.sim.policies import ARMS, Misalign, Plan

ENTER_S = 0.1
LEAVE_S = 2.0
N_STAGES = 4
# Severity (the V_mc dip, in [0, 1]) of recovered mistakes; a terminal failure's interval has
# none, the failure label shape already covers what comes after it.
SEVERITY = {"miss": 0.3, "takeover": 0.6}


def _runs(b: np.ndarray) -> list[tuple[int, int, bool]]:
    """(start, stop, value) of each run of equal values."""
    if b.size == 0:
        return []
    edges = np.flatnonzero(np.diff(b.astype(np.int8))) + 1
    bounds = np.concatenate([[0], edges, [b.size]])
    return [(int(a), int(z), bool(b[a])) for a, z in itertools.pairwise(bounds)]


def debounce(b: np.ndarray, enter: int, leave: int) -> np.ndarray:
    """Drop true runs shorter than `enter`, then fill false gaps shorter than `leave` that follow
    a true run (to the next one, or to the end: a loss the episode does not show for long enough
    is not a loss)."""
    b = b.copy()
    for a, z, v in _runs(b):
        if v and z - a < enter:
            b[a:z] = False
    for a, z, v in _runs(b):
        if not v and a > 0 and z - a < leave:
            b[a:z] = True
    return b


def stage_signal(reward: np.ndarray) -> np.ndarray:
    """Per control step, the debounced stage (0..4) of gym-aloha's instantaneous reward."""
    enter, leave = round(ENTER_S / scene.DT), round(LEAVE_S / scene.DT)
    out = np.zeros(reward.shape, dtype=np.int64)
    for s in range(1, N_STAGES + 1):
        out += debounce(reward >= s, enter, leave)
    return out


def stage_times(stage: np.ndarray) -> list[float | None]:
    """First time (s) each stage 1..4 is reached; a step's reward is the state after it."""
    return [
        float((np.argmax(stage >= s) + 1) * scene.DT) if (stage >= s).any() else None
        for s in range(1, N_STAGES + 1)
    ]


@dataclass
class Mistake:
    cause: str  # miss, drop, push, push-held, release-held, misalign, stall, freeze, drift,
    # slow-stall, slow-drift (the last two start when they start developing, not when evident)
    start: int  # control step at which it is evident
    arm: str | None = None
    obj: int | None = None
    end: int | None = None  # control step at which it is repaired; None: never
    takeover: tuple[int, int] | None = None  # operator segment (steps) that repaired it


@dataclass
class Truth:
    outcome: str  # success | failure
    stages_done: int  # highest stage reached (s_fail for a failure)
    stage_times: list[float | None]
    t_fail: float | None
    reason: str
    intervals: list[tuple[float, float, float]]  # (start_s, end_s, severity), at most 3
    takeovers: list[tuple[float, float]]  # operator segments (s), from the per-step flag
    mistakes: list[Mistake] = field(default_factory=list)
    explained: bool = True  # False: a failure no perturbation accounts for


def _t(step: int) -> float:
    return round(step * scene.DT, 3)


def _lost(touch: np.ndarray, steps: int) -> int | None:
    """First step from which `touch` stays false for `steps` steps (or to the end)."""
    for a, z, v in _runs(touch):
        if not v and z - a >= min(steps, touch.size - a):
            return a
    return None


def _segments(flag: np.ndarray) -> list[tuple[int, int]]:
    return [(a, z) for a, z, v in _runs(flag) if v]


def find_mistakes(plan: Plan, ee: EEPass, rp: Replay) -> list[Mistake]:
    """Every mistake of the episode, in order, with when it became evident and was repaired."""
    leave = round(LEAVE_S / scene.DT)
    segments = _segments(ee.operator)
    closes: dict[str, tuple[int, int]] = {}  # per arm, (step, object) of its last close
    open_: dict[str, Mistake] = {}  # per arm, a grasp mistake not yet repaired
    shut: dict[str, Mistake] = {}  # per arm, the grasp mistake its last check repaired
    pending: Mistake | None = None  # a stall or drift, for the next takeover to repair
    out: list[Mistake] = []
    for step, event, info in ee.notes:
        k = max(step - 1, 0)  # the state a note sees is the one after the previous step
        # Contacts flicker for a step or two; the last 0.1 s tells whether a gripper touches.
        recent = slice(max(k - round(ENTER_S / scene.DT) + 1, 0), k + 1)
        if event == "close":
            closes[info["arm"]] = (step, info["obj"])
        elif event == "check":
            arm, obj = info["arm"], info["obj"]
            a = ARMS.index(arm)
            ok = bool(rp.touch[recent, a, obj].any()) and (
                info["by"] == "touch" or not rp.on_table[k, obj]
            )
            m = open_.get(arm)
            if ok and m is not None:
                m.end = step
                shut[arm] = open_.pop(arm)
            elif not ok and m is None:
                # A miss is evident when the gripper starts closing in the wrong place.
                open_[arm] = Mistake("miss", closes.get(arm, (step,))[0], arm, obj)
                out.append(open_[arm])
        elif event == "regrasp":
            # The policy judged these grasps bad and tries again: a miss as the recording shows
            # it (the gripper re-opens), even where the replayed physics held the object.
            for arm in info["arms"]:
                if arm in open_:
                    continue
                if arm in shut and shut[arm].end == step:
                    shut[arm].end = None
                    open_[arm] = shut.pop(arm)
                else:
                    start, obj = closes[arm]
                    open_[arm] = Mistake("miss", start, arm, obj)
                    out.append(open_[arm])
        elif event in ("stall", "freeze", "drift", "slow-stall", "slow-drift"):
            pending = Mistake(event, step)
            out.append(pending)
        elif event == "takeover":
            seg = next((g for g in segments if g[0] == step), (step, step))
            if pending is not None:
                pending.takeover, pending.end, pending = seg, seg[1], None
            else:
                for m in open_.values():
                    m.takeover = seg
        elif event in ("release", "push"):
            obj = info["obj"]
            holders = [a for a in range(2) if rp.touch[recent, a, obj].any()]
            if not holders:
                continue
            touching = rp.touch[step:, holders, obj].any(axis=1)
            lost = _lost(touching, leave)
            if lost is not None and not touching[-1]:
                out.append(Mistake("drop" if event == "release" else "push", step + lost, obj=obj))
            else:  # still held, but perhaps no longer as the rest of the task needs
                out.append(Mistake(f"{event}-held", step, obj=obj))
        elif event == "aligned" and plan.find(Misalign) is not None:
            out.append(Mistake("misalign", step))
    return out


OBJECTS = {"transfer-cube": ("cube",), "insertion": ("peg", "socket")}


def _failure_reason(task: str, m: Mistake | None, stages_done: int) -> str:
    """A reason an annotator would write; the keyword matcher must read stages_done from it."""
    obj = OBJECTS[task][m.obj] if m is not None and m.obj is not None else None
    if m is None:
        pass
    elif m.cause == "miss" and task == "transfer-cube" and m.arm == "left":
        return "left gripper missed the cube at the handover"
    elif m.cause == "miss" and stages_done == 0:
        return f"{m.arm} gripper kept missing the {obj}"
    elif m.cause == "drop":
        where = (
            "while carrying it to the handover"
            if task == "transfer-cube"
            else "before the insertion"
        )
        return f"dropped the {obj} {where}"
    elif m.cause == "push":
        return f"the {obj} was knocked out of the gripper and dropped"
    elif m.cause in ("push-held", "release-held") and task == "insertion" and stages_done >= 2:
        what = "knocked" if m.cause == "push-held" else "loosened"
        return f"the {obj} was {what} in its gripper, then the peg missed the " + (
            "hole" if stages_done == 3 else "socket"
        )
    elif m.cause == "misalign":
        return "peg missed the hole" if stages_done == 3 else "peg missed the socket"
    return GENERIC[task][stages_done]


# What to write when no perturbation explains a failure, by stages done; each names one stage.
GENERIC = {
    "transfer-cube": (
        "never touched the cube",
        "could not lift the cube",
        "did not complete the handover",
        "did not complete the transfer",
    ),
    "insertion": (
        "could not grasp the peg and socket",
        "could not lift the peg and socket",
        "could not align the peg with the socket",
        "peg missed the hole",
    ),
}


def _success_reason(task: str, repaired: list[Mistake]) -> str:
    parts = []
    for m in repaired:
        obj = OBJECTS[task][m.obj] if m.obj is not None else None
        if m.cause == "miss" and m.takeover is None:
            parts.append(f"{m.arm} gripper missed the {obj} and re-grasped it")
        elif m.cause == "miss":
            parts.append(f"operator took over after the {m.arm} gripper missed the {obj}")
        elif m.cause == "stall":
            parts.append("operator took over after the policy stalled")
        elif m.cause == "freeze":
            parts.append("operator took over after the policy froze holding the lifted cube")
        elif m.cause == "drift":
            parts.append("operator took over after the arm drifted off course")
        elif m.cause == "slow-stall":
            parts.append("operator took over after the policy slowed to a halt")
        elif m.cause == "slow-drift":
            parts.append("operator took over after the arm crept off course")
    return "; ".join(parts)


def _limit(intervals: list[tuple[float, float, float]], most: int = 3):
    """In time order, overlaps merged, at most `most` (the earliest merged first)."""
    merged: list[list[float]] = []
    for a, z, sev in sorted(intervals):
        if merged and a < merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], z)
            merged[-1][2] = max(merged[-1][2], sev)
        else:
            merged.append([a, z, sev])
    while len(merged) > most:
        (a, _, s0), (_, z, s1) = merged[0], merged[1]
        merged[:2] = [[a, z, max(s0, s1)]]
    return [tuple(x) for x in merged]


def episode_truth(
    task: str,
    plan: Plan,
    ee: EEPass,
    rp: Replay,
    match,
    clean_times: list[float | None] | None = None,
) -> Truth:
    """The annotations of one episode. `match(reason) -> stages_done` is the task's keyword
    matcher (vfjax.formats.stages): every failure reason is checked against it here. clean_times: when
    the unperturbed plan reaches each stage, if known (bounds an unexplained failure's time)."""
    stage = stage_signal(rp.reward)
    duration = len(stage) * scene.DT
    reached = int(stage.max(initial=0))
    outcome = "success" if reached == N_STAGES else "failure"
    mistakes = find_mistakes(plan, ee, rp)
    repaired = [m for m in mistakes if m.end is not None]
    terminal = None
    if outcome == "failure":
        unrepaired = [m for m in mistakes if m.end is None]
        terminal = min(unrepaired, key=lambda m: m.start) if unrepaired else None
        # Repairs after the point of no return do not make the episode succeed; leave them out.
        if terminal is not None:
            repaired = [m for m in repaired if m.end <= terminal.start]
    intervals = [
        (_t(m.start), _t(m.end), SEVERITY["takeover" if m.takeover else "miss"])
        for m in repaired
        if m.end > m.start
    ]
    times = stage_times(stage)
    t_fail, reason, explained = None, _success_reason(task, repaired), True
    if outcome == "failure":
        if terminal is not None:
            t_fail = _t(terminal.start)
        else:  # nothing planned explains it: it went wrong once it reached its last stage,
            # and no later than the clean run made the next one
            explained = False
            t_fail = times[reached - 1] if reached else 0.0
            if clean_times is not None and clean_times[reached] is not None:
                t_fail = min(t_fail, clean_times[reached])
        reason = _failure_reason(task, terminal, reached)
        if match(reason) != reached:
            reason = GENERIC[task][reached]
        if match(reason) != reached:
            raise RuntimeError(f"{task}: reason {reason!r} does not read as {reached} stages done")
        intervals.append((t_fail, round(duration, 3), 0.0))
    takeovers = [(_t(a), _t(z)) for a, z in _segments(ee.operator)]
    return Truth(
        outcome=outcome,
        stages_done=reached,
        stage_times=times,
        t_fail=t_fail,
        reason=reason,
        intervals=_limit(intervals),
        takeovers=takeovers,
        mistakes=mistakes,
        explained=explained,
    )
