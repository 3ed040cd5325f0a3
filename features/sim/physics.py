"""Running a plan through the physics: the scripted policy in the end-effector scene, then the
replay of its joint trajectory in the joint-position scene, which is what the dataset records.

This is how the ACT repository records its scripted episodes (record_sim_episodes.py): a mocap
weld is the inverse kinematics, and the joint-controlled robot then executes the joint targets.
The policy is closed-loop in the first pass (it looks at the scene to decide on a re-grasp); a
push on an object is applied at the same control steps in both passes. Ground truth is read from
the replay's physics only.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import mujoco
import numpy as np

from features.sim import scene
from features.sim.policies import ARMS, SCRIPTS, Move, Plan, Pose, lerp_pose

SUBSTEPS = round(scene.DT / 0.002)  # the scenes' timestep is 2 ms


class _Contacts:
    """Which gripper holds which object, from the contact list (either finger counts)."""

    def __init__(self, model: mujoco.MjModel, task: scene.TaskSpec):
        self.fingers = {
            arm: {
                model.geom(f"vx300s_{arm}/10_{side}_gripper_finger").id
                for side in ("left", "right")
            }
            for arm in ARMS
        }
        self.table = model.geom("table").id
        self.objects = []
        for name in task.objects:
            body = model.joint(name).bodyid[0]
            self.objects.append({g for g in range(model.ngeom) if model.geom_bodyid[g] == body})

    def touch(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(touch[arm_index, object], on_table[object]) from the current contacts."""
        pairs = data.contact.geom[: data.ncon]
        on_table = np.zeros(len(self.objects), dtype=bool)
        touch = np.zeros((2, len(self.objects)), dtype=bool)
        for g1, g2 in pairs.tolist():
            for i, geoms in enumerate(self.objects):
                if g1 in geoms or g2 in geoms:
                    other = g2 if g1 in geoms else g1
                    if other == self.table:
                        on_table[i] = True
                    for a, arm in enumerate(ARMS):
                        if other in self.fingers[arm]:
                            touch[a, i] = True
        return touch, on_table

    def held(self, data: mujoco.MjData) -> np.ndarray:
        """held[arm_index, object]: the arm's fingers touch the object and it is off the table."""
        touch, on_table = self.touch(data)
        return touch & ~on_table


@dataclass
class EEPass:
    """The policy's pass: per control step the joint targets it implies and who commanded them."""

    actions: np.ndarray  # [T, 14] joint targets (rad) and gripper commands (0..1)
    operator: np.ndarray  # [T] bool: the scripted operator commanded this step
    pushes: list[tuple[int, int, np.ndarray]]  # (step, object, force)
    notes: list[tuple[int, str, dict]]  # (step, event, info) as the script recorded them


class _EEWorld:
    """The policies.World a script reads, over the end-effector scene's live data."""

    def __init__(self, data: mujoco.MjData, contacts: _Contacts, slices: list[slice]):
        self.data, self.contacts, self._slices = data, contacts, slices
        self.step = 0
        self.left = Pose(scene.MOCAP_START[0].copy(), np.array([1.0, 0, 0, 0]), 0.0)
        self.right = Pose(scene.MOCAP_START[1].copy(), np.array([1.0, 0, 0, 0]), 0.0)
        self.notes: list[tuple[int, str, dict]] = []

    def object_pos(self, i: int) -> np.ndarray:
        return self.data.qpos[self._slices[i]][:3].copy()

    def holding(self, arm: str, i: int) -> bool:
        return bool(self.contacts.held(self.data)[ARMS.index(arm), i])

    def touching(self, arm: str, i: int) -> bool:
        return bool(self.contacts.touch(self.data)[0][ARMS.index(arm), i])

    def note(self, event: str, **info) -> None:
        self.notes.append((self.step, event, info))


def _set_objects(data, slices, objects: np.ndarray) -> None:
    for i, s in enumerate(slices):
        data.qpos[s] = objects[7 * i : 7 * i + 7]


def _timing(move: Move, n: int):
    u = np.arange(1, n + 1) / n
    return u * u * (3 - 2 * u) if move.smooth else u  # smoothstep for a person's moves


class Sim:
    """One task's two compiled scenes (loaded once, reused by every episode) and, if asked, the
    cameras that render the joint scene."""

    def __init__(
        self,
        task: scene.TaskSpec,
        frame_steps: int,
        camera_hw: tuple[int, int] | None,
        mujoco3_fixes: bool = True,
    ):
        self.task, self.frame_steps = task, frame_steps
        self.ee_model = scene.load_model(task, "ee", mujoco3_fixes)
        self.joint_model = scene.load_model(task, "joint", mujoco3_fixes)
        self.cameras = scene.Cameras(self.joint_model, *camera_hw) if camera_hw else None
        self.render_s = 0.0  # time spent rendering, all episodes

    def close(self) -> None:
        if self.cameras is not None:
            self.cameras.close()
            self.cameras = None


def run_policy(sim: Sim, plan: Plan) -> EEPass:
    """Run the plan's script in the end-effector scene, physics only."""
    task, model, frame_steps = sim.task, sim.ee_model, sim.frame_steps
    data = mujoco.MjData(model)
    contacts = _Contacts(model, task)
    slices = scene.object_qpos_slices(model, task)
    data.qpos[:16] = scene.START_ARM_POSE
    _set_objects(data, slices, plan.objects)
    world = _EEWorld(data, contacts, slices)
    for a, arm in enumerate(ARMS):
        data.mocap_pos[a] = getattr(world, arm).xyz
        data.mocap_quat[a] = getattr(world, arm).quat
    close = scene.GRIPPER_CLOSE
    data.ctrl[:] = [close, -close, close, -close]
    mujoco.mj_forward(model, data)

    max_steps = round(plan.max_s / scene.DT)
    max_steps -= max_steps % frame_steps
    actions, operator, pushes = [], [], []
    body_of = [model.joint(name).bodyid[0] for name in task.objects]
    script = SCRIPTS[task.name](world, plan, frame_steps)
    for move in script:
        n = max(1, round(move.duration_s / scene.DT))
        start = {arm: getattr(world, arm) for arm in ARMS}
        goal = {arm: getattr(move, arm) or start[arm] for arm in ARMS}
        for u in _timing(move, n):
            if world.step >= max_steps:
                break
            poses = [lerp_pose(start[arm], goal[arm], float(u)) for arm in ARMS]
            for a, pose in enumerate(poses):
                data.mocap_pos[a] = pose.xyz
                data.mocap_quat[a] = pose.quat
                g = scene.gripper_to_ctrl(pose.grip)
                data.ctrl[2 * a : 2 * a + 2] = [g, -g]
            data.xfrc_applied[:] = 0
            if move.push is not None:
                obj, force = move.push
                data.xfrc_applied[body_of[obj], :3] = force
                pushes.append((world.step, obj, np.asarray(force, dtype=np.float64)))
            mujoco.mj_step(model, data, SUBSTEPS)
            # The joint target of this step is where the welded arm got to; the gripper target is
            # the command itself (as ACT's recorder replaces the finger positions by the command).
            q = data.qpos
            actions.append(np.concatenate([q[0:6], [poses[0].grip], q[8:14], [poses[1].grip]]))
            operator.append(move.operator)
            world.step += 1
        world.left, world.right = goal["left"], goal["right"]
        if world.step >= max_steps:
            break
    script.close()
    steps = len(actions) - len(actions) % frame_steps
    return EEPass(
        actions=np.asarray(actions[:steps]),
        operator=np.asarray(operator[:steps], dtype=bool),
        pushes=[p for p in pushes if p[0] < steps],
        notes=[n for n in world.notes if n[0] <= steps],
    )


@dataclass
class Replay:
    """What the joint scene did, per control step, and the frames it kept."""

    reward: np.ndarray  # [T] int: gym-aloha stage reward after the step
    touch: np.ndarray  # [T, 2, n_objects] bool after the step: the arm's fingers touch it
    on_table: np.ndarray  # [T, n_objects] bool after the step
    state: np.ndarray  # [n_frames, 14] observation.state at each kept frame
    frames: list[dict[str, np.ndarray]] = field(default_factory=list)  # images, if rendered
    # [n_frames, 7 * n_objects] each object's free-joint pose (xyz, quat wxyz) at each kept frame
    objects: np.ndarray | None = None


def replay(sim: Sim, plan: Plan, ee: EEPass, render: bool = False) -> Replay:
    """Execute the joint targets in the joint-position scene; render the kept frames if asked."""
    task, model, frame_steps = sim.task, sim.joint_model, sim.frame_steps
    if render and sim.cameras is None:
        raise ValueError("this Sim was made without cameras (camera_hw=None)")
    data = mujoco.MjData(model)
    slices = scene.object_qpos_slices(model, task)
    data.qpos[:16] = scene.START_ARM_POSE
    data.ctrl[:] = scene.START_ARM_POSE
    _set_objects(data, slices, plan.objects)
    mujoco.mj_forward(model, data)
    reward_fn = scene.StageReward(model, task)
    contacts = _Contacts(model, task)
    body_of = [model.joint(name).bodyid[0] for name in task.objects]
    pushes = {step: (obj, force) for step, obj, force in ee.pushes}
    T = len(ee.actions)
    rewards = np.zeros(T, dtype=np.int64)
    touch = np.zeros((T, 2, len(slices)), dtype=bool)
    on_table = np.zeros((T, len(slices)), dtype=bool)
    states, frames, objects = [], [], []
    for t in range(T):
        if t % frame_steps == 0:
            states.append(scene.joint_obs(data))
            objects.append(np.concatenate([data.qpos[s] for s in slices]))
            if render:
                t0 = time.perf_counter()
                frames.append(sim.cameras.render(data))
                sim.render_s += time.perf_counter() - t0
        data.ctrl[:] = scene.joint_ctrl(ee.actions[t])
        data.xfrc_applied[:] = 0
        if t in pushes:
            obj, force = pushes[t]
            data.xfrc_applied[body_of[obj], :3] = force
        mujoco.mj_step(model, data, SUBSTEPS)
        rewards[t] = reward_fn(data)
        touch[t], on_table[t] = contacts.touch(data)
    return Replay(rewards, touch, on_table, np.asarray(states), frames, np.asarray(objects))
