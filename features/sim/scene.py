"""The gym-aloha ALOHA scenes in plain MuJoCo: the model settings that MuJoCo 3 needs, stage rewards
and cheap headless rendering.

The scene files are the gym-aloha package's own (`gym_aloha/assets`), loaded unchanged; the two
settings below are applied to the compiled model, in this project's code, every time it is loaded.
Why they are needed is measured in ../shared/ENVIRONMENT.md ("Simulation for data with real
failures"); `tests/test_sim_scene.py` checks that clean scripted episodes succeed with them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

DT = 0.02  # control period (50 Hz), as gym-aloha and the ACT recordings
# MuJoCo 3 softens a weld's rotational rows differently from 2.3.7; with the scene's soft mocap
# welds the gripper then sits rolled and one finger misses. A torquescale of about 20 (5 to 40
# all work) restores 2.3.7's behaviour seed for seed.
WELD_TORQUESCALE = 20.0
_WELD_TORQUESCALE_INDEX = 10  # eq_data of a weld: anchor(3), relpose pos(3), quat(4), torquescale
# Dataset camera keys (observation.images.<key>) as on the real ALOHA datasets, and the scene's
# camera each renders; features/views.py's default ALOHA views read these keys.
CAMERAS = {"cam_high": "top", "cam_left_wrist": "left_wrist", "cam_right_wrist": "right_wrist"}

# gym-aloha's gripper normalisation (constants.py): 0 closed, 1 open, on the left finger's slide.
GRIPPER_OPEN, GRIPPER_CLOSE = 0.05800, 0.01844


def gripper_to_ctrl(g: float) -> float:
    return g * (GRIPPER_OPEN - GRIPPER_CLOSE) + GRIPPER_CLOSE


def gripper_from_qpos(x: float) -> float:
    return (x - GRIPPER_CLOSE) / (GRIPPER_OPEN - GRIPPER_CLOSE)


# gym-aloha's START_ARM_POSE: per arm 6 joints then the two finger slides.
START_ARM_POSE = np.array(
    [0, -0.96, 1.16, 0, -0.3, 0, 0.02239, -0.02239] * 2,
    dtype=np.float64,
)
# Where the mocap bodies sit with the arms at START_ARM_POSE (gym-aloha's sim_end_effector.py).
MOCAP_START = (
    np.array([-0.31718881, 0.5, 0.29525084]),
    np.array([0.31718881, 0.49999888, 0.29525084]),
)


@dataclass(frozen=True)
class TaskSpec:
    name: str
    task_string: str  # the LeRobot task text
    ee_xml: str  # mocap (end-effector) scene: where the scripted policy runs
    joint_xml: str  # joint-position scene: what is recorded
    objects: tuple[str, ...]  # free-joint names of the objects, in qpos order


TASKS: dict[str, TaskSpec] = {
    "transfer-cube": TaskSpec(
        name="transfer-cube",
        task_string="Pick up the cube with the right arm and transfer it to the left arm.",
        ee_xml="bimanual_viperx_end_effector_transfer_cube.xml",
        joint_xml="bimanual_viperx_transfer_cube.xml",
        objects=("red_box_joint",),
    ),
    "insertion": TaskSpec(
        name="insertion",
        task_string="Insert the peg into the socket.",
        ee_xml="bimanual_viperx_end_effector_insertion.xml",
        joint_xml="bimanual_viperx_insertion.xml",
        objects=("red_peg_joint", "blue_socket_joint"),
    ),
}


def get_task(name: str) -> TaskSpec:
    if name not in TASKS:
        raise ValueError(f"unknown sim task {name!r} (known: {', '.join(TASKS)})")
    return TASKS[name]


def assets_dir() -> Path:
    import gym_aloha

    return Path(gym_aloha.__file__).resolve().parent / "assets"


def load_model(task: TaskSpec, scene: str, mujoco3_fixes: bool = True) -> mujoco.MjModel:
    """The compiled `scene` ("ee" or "joint") of a task with this project's physics and render
    settings applied."""
    if scene not in ("ee", "joint"):
        raise ValueError(f"scene must be 'ee' or 'joint', not {scene!r}")
    path = assets_dir() / (task.ee_xml if scene == "ee" else task.joint_xml)
    if not path.is_file():
        raise FileNotFoundError(
            f"gym-aloha scene {path} is missing (is gym-aloha 0.1.5 installed?)"
        )
    return apply_settings(mujoco.MjModel.from_xml_path(str(path)), mujoco3_fixes)


def apply_settings(model: mujoco.MjModel, mujoco3_fixes: bool = True) -> mujoco.MjModel:
    """This project's settings, in place: the two MuJoCo 3 fixes (mujoco3_fixes=False leaves
    them out, to measure what they do) and cheap rendering."""
    if mujoco3_fixes:
        # multiccd (on by default since MuJoCo 3.8.0) leaves the joint-space insertion ~1 mm short.
        model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_MULTICCD)
        welds = model.eq_type == int(mujoco.mjtEq.mjEQ_WELD)
        model.eq_data[welds, _WELD_TORQUESCALE_INDEX] = WELD_TORQUESCALE
    # Cheap rendering: no multisampling, no shadows (the scene asks for 4x MSAA, 4096 px shadows).
    model.vis.quality.offsamples = 0
    model.vis.quality.shadowsize = 0
    model.light_castshadow[:] = 0
    return model


def object_qpos_slices(model: mujoco.MjModel, task: TaskSpec) -> list[slice]:
    out = []
    for name in task.objects:
        j = model.joint(name)
        out.append(slice(int(j.qposadr[0]), int(j.qposadr[0]) + 7))
    return out


def sample_object_poses(task: TaskSpec, rng: np.random.Generator) -> np.ndarray:
    """Initial object poses (7 per object: xyz, quat wxyz) from the ranges of gym_aloha/utils.py."""
    if task.name == "transfer-cube":
        ranges = [((0.0, 0.2), (0.4, 0.6))]
    else:  # insertion: peg on the right, socket on the left
        ranges = [((0.1, 0.2), (0.4, 0.6)), ((-0.2, -0.1), (0.4, 0.6))]
    poses = []
    for (x0, x1), (y0, y1) in ranges:
        poses += [rng.uniform(x0, x1), rng.uniform(y0, y1), 0.05, 1.0, 0.0, 0.0, 0.0]
    return np.array(poses)


class StageReward:
    """gym-aloha's per-step stage reward (0 to 4) from the contact list, by geom id.

    The same rules as gym_aloha/tasks/sim.py (TransferCubeTask and InsertionTask get_reward), on
    the same ordered (geom1, geom2) pairs; `tests/test_sim_scene.py` checks parity with them.
    """

    def __init__(self, model: mujoco.MjModel, task: TaskSpec):
        self.task = task.name

        def gid(name):
            return model.geom(name).id

        self.left_finger = gid("vx300s_left/10_left_gripper_finger")
        self.right_finger = gid("vx300s_right/10_right_gripper_finger")
        self.table = gid("table")
        if task.name == "transfer-cube":
            self.box = gid("red_box")
        else:
            self.peg = gid("red_peg")
            self.pin = gid("pin")
            self.socket = {gid(f"socket-{i}") for i in range(1, 5)}

    def pairs(self, data: mujoco.MjData) -> set[tuple[int, int]]:
        n = data.ncon
        if n == 0:
            return set()
        geom = data.contact.geom[:n]
        return set(zip(geom[:, 0].tolist(), geom[:, 1].tolist(), strict=True))

    def __call__(self, data: mujoco.MjData) -> int:
        c = self.pairs(data)
        if self.task == "transfer-cube":
            left = (self.box, self.left_finger) in c
            right = (self.box, self.right_finger) in c
            table = (self.box, self.table) in c
            reward = 0
            if right:
                reward = 1
            if right and not table:
                reward = 2
            if left:
                reward = 3
            if left and not table:
                reward = 4
            return reward
        right = (self.peg, self.right_finger) in c
        left = any((s, self.left_finger) in c for s in self.socket)
        peg_table = (self.peg, self.table) in c
        socket_table = any((s, self.table) in c for s in self.socket)
        peg_socket = any((self.peg, s) in c for s in self.socket)
        reward = 0
        if left and right:
            reward = 1
        if left and right and not peg_table and not socket_table:
            reward = 2
        if peg_socket and not peg_table and not socket_table:
            reward = 3
        if (self.peg, self.pin) in c:
            reward = 4
        return reward


def joint_obs(data: mujoco.MjData) -> np.ndarray:
    """The 14-dim observation.state of gym-aloha: per arm 6 joints (rad), then the gripper (0..1)."""
    q = data.qpos
    return np.concatenate(
        [q[0:6], [gripper_from_qpos(q[6])], q[8:14], [gripper_from_qpos(q[14])]]
    ).astype(np.float32)


def joint_ctrl(action: np.ndarray) -> np.ndarray:
    """The joint scene's 16 actuator targets for a 14-dim action (gym-aloha's before_step)."""
    gl, gr = gripper_to_ctrl(action[6]), gripper_to_ctrl(action[13])
    return np.concatenate([action[0:6], [gl, -gl], action[7:13], [gr, -gr]])


class Cameras:
    """Renders the three dataset cameras of one model at one resolution, without shadows,
    reflections or multisampling (Mesa's software renderer spends its time on those)."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int):
        if height > model.vis.global_.offheight or width > model.vis.global_.offwidth:
            raise ValueError(
                f"camera size {height}x{width} exceeds the scene's offscreen buffer "
                f"{model.vis.global_.offheight}x{model.vis.global_.offwidth}"
            )
        chosen = getattr(mujoco, "GLContext", None)
        if chosen is not None and chosen.__module__.startswith("mujoco.glfw"):
            # MuJoCo picks its GL platform once, when it is imported.
            raise RuntimeError(
                "mujoco was imported with a windowed GL platform (GLFW): set MUJOCO_GL=egl (or "
                "osmesa) in the environment, or import features.sim before mujoco"
            )
        try:
            self._renderer = mujoco.Renderer(model, height, width)
        except Exception as e:  # the GL context is what fails on a machine without Mesa/EGL
            raise RuntimeError(
                f"could not open a headless OpenGL context (MUJOCO_GL={os.environ['MUJOCO_GL']}): "
                f"{e}. Install Mesa's EGL or OSMesa (apt: libegl1 libegl-mesa0 libgl1 libosmesa6) "
                "or set MUJOCO_GL=osmesa"
            ) from e
        flags = self._renderer.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = 0

    def render(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        out = {}
        for key, camera in CAMERAS.items():
            self._renderer.update_scene(data, camera=camera)
            out[key] = self._renderer.render()  # a fresh (H, W, 3) uint8 array per call
        return out

    def close(self) -> None:
        self._renderer.close()
