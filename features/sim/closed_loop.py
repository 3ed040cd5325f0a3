"""A learned policy in the simulated scene: its training data with the objects' poses, and
closed-loop trials scored by the same ground truth as the recorded episodes.

`policy_dataset` writes, beside a `vf sim` dataset, a companion LeRobot dataset of the same
episodes (same plans, same physics, frame for frame, checked against the original's state) with
`observation.environment_state`, the objects' poses, which the rendered dataset does not carry;
it has no videos, so a state-based policy trains on it without decoding any. Its `index`,
`episode_index` and `frame_index` are the original's, so a sidecar of `vf weights` for one
joins the other.

`run_trials` executes a policy in the joint-position scene, every trial from its own seeded
initial object pose, all trials in lockstep so that the policy answers one batch per frame.
The policy sees what the dataset recorded (state and object pose at the frame's start) and its
action is the frame's joint target, reached by linear interpolation over the frame's control
steps as the recorded trajectories approach theirs. Scores come from the stage reward that
truth.py debounces: stages reached and when, success (stage 4), catastrophic (at most stage
1), repeat-grasps (a gripper closing again after it had held an object; and those of them in
which the closing fingers touch the object within CLOSE_S), and the longest motionless stretch
after the lift (every arm joint moving less than STILL_RAD a frame): a deadlock.
"""

from __future__ import annotations

import json
import os
import shutil
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from features.scheduling import normal_scheduling
from features.sim import episodes as E
from features.sim import physics, scene, truth
from features.sim.policies import ARMS
from features.sim.writer import ANNOTATIONS, ROBOT_TYPE, SIM_JSON

ENV_STATE = "observation.environment_state"
GRIP_CLOSED = 0.5  # a gripper command below this is closing (commands are 0 closed .. 1 open)
CLOSE_S = 1.5  # a closing gripper that touches an object within this long closed on it
STILL_RAD = 2e-3  # a frame in which no arm joint moves more than this is motionless
ARM_JOINTS = [*range(6), *range(7, 13)]  # observation.state without the two grippers


def env_state_names(task: scene.TaskSpec) -> list[str]:
    return [f"{obj}_{c}" for obj in task.objects for c in ("x", "y", "z", "qw", "qx", "qy", "qz")]


def policy_features(task: scene.TaskSpec) -> dict:
    from features.sim.writer import JOINT_NAMES

    return {
        "observation.state": {"dtype": "float32", "shape": (14,), "names": JOINT_NAMES},
        ENV_STATE: {
            "dtype": "float32",
            "shape": (7 * len(task.objects),),
            "names": env_state_names(task),
        },
        "action": {"dtype": "float32", "shape": (14,), "names": JOINT_NAMES},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "intervention": {"dtype": "bool", "shape": (1,), "names": None},
    }


def read_sim_record(root: Path) -> dict:
    return json.loads((Path(root) / ANNOTATIONS / SIM_JSON).read_text())


def _dataset_states(root: Path) -> dict[int, np.ndarray]:
    import pyarrow.parquet as pq

    out: dict[int, list] = {}
    for f in sorted((Path(root) / "data").rglob("*.parquet")):
        t = pq.read_table(f, columns=["episode_index", "frame_index", "observation.state"])
        ep = t["episode_index"].to_numpy()
        fi = t["frame_index"].to_numpy()
        st = np.stack(t["observation.state"].to_numpy(zero_copy_only=False))
        for e in np.unique(ep):
            rows = ep == e
            out.setdefault(int(e), []).append((fi[rows], st[rows]))
    merged = {}
    for e, parts in out.items():
        fi = np.concatenate([p[0] for p in parts])
        st = np.concatenate([p[1] for p in parts])
        merged[e] = st[np.argsort(fi)]
    return merged


def policy_dataset(
    sim_root: Path, out: Path, progress: Callable[[int, int], None] | None = None
) -> dict:
    """Write the companion dataset of a `vf sim` dataset (see the module docstring) at `out`;
    returns {"episodes", "frames", "seconds"}. Raises if a replayed state differs from the
    recorded one (the physics would not be the one that made the dataset)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rec = read_sim_record(sim_root)
    task_name, seed, fps = rec["task"], int(rec["seed"]), int(rec["fps"])
    spec = scene.get_task(task_name)
    sim = physics.Sim(spec, 50 // fps, None)
    recorded = _dataset_states(sim_root)
    if out.exists():
        raise FileExistsError(f"{out} exists")
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    t0 = time.perf_counter()
    frames = 0
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "Converting input from bool", RuntimeWarning)
        ds = LeRobotDataset.create(
            repo_id=f"vfjax/sim-{task_name}-state",
            fps=fps,
            features=policy_features(spec),
            root=tmp,
            robot_type=ROBOT_TYPE,
            use_videos=False,
        )
        eps = rec["episodes"]
        for n, r in enumerate(eps):
            i = int(r["episode"])
            plan = E.make_plan(task_name, r["kind"], seed, i, float(r["plan"]["max_s"]))
            if not np.allclose(plan.objects, r["plan"]["objects"], atol=1e-6):
                raise RuntimeError(f"episode {i}: the plan drawn again differs from sim.json's")
            ee = physics.run_policy(sim, plan)
            rp = physics.replay(sim, plan, ee)
            state = rp.state.astype(np.float32)
            if not np.array_equal(state, recorded[i]):
                raise RuntimeError(
                    f"episode {i}: replayed state differs from {sim_root}'s observation.state"
                )
            last = np.arange(sim.frame_steps - 1, len(ee.actions), sim.frame_steps)
            stage = truth.stage_signal(rp.reward)[last].astype(np.float32)
            action = ee.actions[last].astype(np.float32)
            operator = ee.operator[:: sim.frame_steps]
            objects = rp.objects.astype(np.float32)
            for k in range(len(state)):
                ds.add_frame(
                    {
                        "observation.state": state[k],
                        ENV_STATE: objects[k],
                        "action": action[k],
                        "next.reward": stage[k : k + 1],
                        "next.success": stage[k : k + 1] == truth.N_STAGES,
                        "intervention": operator[k : k + 1],
                        "task": spec.task_string,
                    }
                )
            ds.save_episode()
            frames += len(state)
            if progress is not None:
                progress(n + 1, len(eps))
        ds.finalize()
    os.replace(tmp, out)
    return {"episodes": len(rec["episodes"]), "frames": frames, "seconds": time.perf_counter() - t0}


def bad_frames(record: dict, n_frames: int, fps: int) -> np.ndarray:
    """Ground truth of one sim.json episode: the autonomous frames inside a mistake that an
    operator later repaired, from the mistake's onset to the takeover (the run-up a critic
    should flag). A frame counts if its control steps overlap [onset, takeover start)."""
    bad = np.zeros(n_frames, dtype=bool)
    t = np.arange(n_frames) / fps
    for m in record["mistakes"]:
        if m["takeover"] is None:
            continue
        bad |= (t + 1.0 / fps > m["start_s"]) & (t < m["takeover"][0])
    return bad


def initial_conditions(task: str, n: int, seed: int) -> np.ndarray:
    """[n, 7 * n_objects] object poses, trial i's from its own stream of (seed, i): a trial's
    start does not depend on how many trials there are. The stream (seed, 2, i) is apart from
    every dataset episode's (seed, 0, i) and the kinds' (seed, 1)."""
    spec = scene.get_task(task)
    return np.stack(
        [
            scene.sample_object_poses(
                spec, np.random.default_rng(np.random.SeedSequence([seed, 2, i]))
            )
            for i in range(n)
        ]
    )


@dataclass
class Trial:
    """One closed-loop trial's outcome."""

    index: int
    objects: list[float]  # the initial object poses
    stages_done: int
    stage_times: list[float | None]
    success: bool
    duration_s: float  # time to success, or the time limit
    catastrophic: bool  # nothing after the first stage
    repeat_grasps: int  # closings of a gripper on an object it had already held
    closes: int  # gripper closings, both arms
    repeat_grasps_on_object: int = 0  # those of repeat_grasps whose fingers then touch it
    still_after_lift_s: float = 0.0  # longest motionless stretch after stage 2 (lifted), s


# policy(state [B, 14], environment_state [B, 7 * n_objects]) -> action [B, 14]
PolicyFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


class _Env:
    def __init__(self, model, task, objects):
        self.model = model
        self.data = mujoco.MjData(model)
        self.slices = scene.object_qpos_slices(model, task)
        self.data.qpos[:16] = scene.START_ARM_POSE
        self.data.ctrl[:] = scene.START_ARM_POSE
        for i, s in enumerate(self.slices):
            self.data.qpos[s] = objects[7 * i : 7 * i + 7]
        mujoco.mj_forward(model, self.data)
        self.reward_fn = scene.StageReward(model, task)
        self.contacts = physics._Contacts(model, task)
        self.target = scene.joint_obs(self.data).astype(np.float64)
        self.rewards: list[int] = []
        self.held_before = np.zeros((2, len(task.objects)), dtype=bool)
        self.closes = 0
        self.repeats = 0
        self.repeats_on_object = 0
        self.closing = np.zeros(2, dtype=np.int64)  # per arm, frames left to touch the object
        self.joints: list[np.ndarray] = []  # the arm joints at each frame's start
        self.done = False
        self.kept: dict[str, list] = {"qpos": [], "action": []}

    def obs(self) -> tuple[np.ndarray, np.ndarray]:
        objects = np.concatenate([self.data.qpos[s] for s in self.slices])
        return scene.joint_obs(self.data), objects.astype(np.float32)

    def step_frame(self, action: np.ndarray, frame_steps: int, enter: int) -> None:
        action = np.asarray(action, dtype=np.float64)
        self.joints.append(scene.joint_obs(self.data)[ARM_JOINTS])
        frame_s = frame_steps * scene.DT
        for a, g in enumerate((6, 13)):  # a closing command: open before, closed now
            if self.target[g] >= GRIP_CLOSED > action[g]:
                self.closes += 1
                repeat = bool(self.held_before[a].any())
                self.repeats += int(repeat)
                if repeat:
                    self.closing[a] = max(1, round(CLOSE_S / frame_s))
        start = self.target
        for j in range(frame_steps):
            u = (j + 1) / frame_steps
            self.data.ctrl[:] = scene.joint_ctrl(start + u * (action - start))
            mujoco.mj_step(self.model, self.data, physics.SUBSTEPS)
            self.rewards.append(self.reward_fn(self.data))
        self.held_before |= self.contacts.held(self.data)  # once a frame: held for 0.1 s at least
        if self.closing.any():
            touch = self.contacts.touch(self.data)[0].any(axis=1)
            self.repeats_on_object += int((touch & (self.closing > 0)).sum())
            self.closing = np.where(touch, 0, np.maximum(self.closing - 1, 0))
        self.target = action
        tail = self.rewards[-enter:]
        self.done = len(tail) == enter and min(tail) >= truth.N_STAGES


def still_after(joints: Sequence[np.ndarray], lifted_s: float | None, frame_s: float) -> float:
    """The longest run of motionless frames (no joint moving more than STILL_RAD from one
    frame's start to the next) that starts at or after `lifted_s`, in seconds; 0 if never
    lifted."""
    if lifted_s is None or len(joints) < 2:
        return 0.0
    q = np.asarray(joints)
    still = np.abs(np.diff(q, axis=0)).max(axis=1) < STILL_RAD  # frame k -> k + 1
    still[: int(np.ceil(lifted_s / frame_s - 1e-9))] = False
    best = run = 0
    for s in still:
        run = run + 1 if s else 0
        best = max(best, run)
    return round(best * frame_s, 3)


def run_trials(
    task: str,
    objects: np.ndarray,
    policy: PolicyFn,
    fps: int = 10,
    max_s: float = E.MAX_S,
    keep: Sequence[int] = (),
) -> tuple[list[Trial], dict[int, dict[str, np.ndarray]]]:
    """Run one trial per row of `objects` in lockstep; a trial stops once it has succeeded (the
    stage reward held at 4 for ENTER_S) or at `max_s`. Returns the trials and, for the trial
    indices in `keep`, per frame the joint scene's `qpos` at the frame's start, the policy's
    `action` and the debounced `stage` at its end (to render and score them later)."""
    spec = scene.get_task(task)
    model = scene.load_model(spec, "joint")
    frame_steps = 50 // fps
    enter = round(truth.ENTER_S / scene.DT)
    envs = [_Env(model, spec, o) for o in objects]
    n_frames = round(max_s * fps)
    for _ in range(n_frames):
        live = [e for e in envs if not e.done]
        if not live:
            break
        obs = [e.obs() for e in envs]
        actions = policy(np.stack([o[0] for o in obs]), np.stack([o[1] for o in obs]))
        for i, e in enumerate(envs):
            if i in keep and not e.done:
                e.kept["qpos"].append(e.data.qpos.copy())
                e.kept["action"].append(np.asarray(actions[i], np.float32))
            if not e.done:
                e.step_frame(actions[i], frame_steps, enter)
    trials = []
    for i, e in enumerate(envs):
        stage = truth.stage_signal(np.asarray(e.rewards))
        reached = int(stage.max(initial=0))
        times = truth.stage_times(stage)
        success = reached == truth.N_STAGES
        trials.append(
            Trial(
                index=i,
                objects=[round(float(x), 6) for x in objects[i]],
                stages_done=reached,
                stage_times=times,
                success=success,
                duration_s=float(times[-1]) if success else len(e.rewards) * scene.DT,
                catastrophic=reached <= 1,
                repeat_grasps=e.repeats,
                closes=e.closes,
                repeat_grasps_on_object=e.repeats_on_object,
                still_after_lift_s=still_after(e.joints, times[1], 1 / fps),
            )
        )
    kept = {}
    for i in keep:
        e = envs[i]
        stage = truth.stage_signal(np.asarray(e.rewards))
        n = len(e.kept["qpos"])
        kept[i] = {
            "qpos": np.asarray(e.kept["qpos"]),
            "action": np.asarray(e.kept["action"]),
            "stage": stage[np.arange(1, n + 1) * frame_steps - 1].astype(np.float32),
        }
    return trials, kept


def write_rollouts(
    out: Path, task: str, rollouts: Sequence[dict], hw: tuple[int, int], fps: int = 10
) -> Path:
    """Closed-loop rollouts (run_trials' kept trials) as a LeRobot dataset laid out as `vf sim`
    writes one (three cameras rendered from the recorded qpos, state, action, stage reward), so
    that `vf extract` and the critic read it as they read the training data."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from features.sim.writer import features

    spec = scene.get_task(task)
    model = scene.load_model(spec, "joint")
    data = mujoco.MjData(model)
    cameras = scene.Cameras(model, *hw)
    # lerobot's SVT-AV1 encoder, as root, would leave this process's threads real-time
    with warnings.catch_warnings(), normal_scheduling():
        warnings.filterwarnings("ignore", "Converting input from bool", RuntimeWarning)
        try:
            ds = LeRobotDataset.create(
                repo_id=f"vfjax/sim-{task}-rollouts", fps=fps, features=features(*hw),
                root=out, robot_type=ROBOT_TYPE, use_videos=True,
            )  # fmt: skip
            for r in rollouts:
                for q, a, st in zip(r["qpos"], r["action"], r["stage"], strict=True):
                    data.qpos[:] = q
                    mujoco.mj_forward(model, data)
                    frame = {f"observation.images.{k}": v for k, v in cameras.render(data).items()}
                    frame.update({
                        "observation.state": scene.joint_obs(data), "action": a,
                        "next.reward": np.array([st], np.float32),
                        "next.success": np.array([st == truth.N_STAGES]),
                        "intervention": np.array([False]), "task": spec.task_string,
                    })  # fmt: skip
                    ds.add_frame(frame)
                ds.save_episode()
            ds.finalize()
        finally:
            cameras.close()
    _rollout_failures(out, rollouts, fps)
    return out


def _rollout_failures(root: Path, rollouts: Sequence[dict], fps: int) -> None:
    """annotations/failures.csv (vfjax.formats.annotations' single-point table) for the failed
    rollouts, so that the critic's labels are defined on them: the stages reached, and as the
    failure time the moment the last of them was reached (the rule `vf sim` uses for a
    failure no perturbation explains), 0 if none was."""
    import csv

    from vfjax.formats.annotations import FAILURES_COLUMNS

    (root / ANNOTATIONS).mkdir(exist_ok=True)
    with (root / ANNOTATIONS / "failures.csv").open("w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(FAILURES_COLUMNS)
        for e, r in enumerate(rollouts):
            stage = np.asarray(r["stage"])
            done = int(stage.max(initial=0))
            if done == truth.N_STAGES:
                continue
            t = float(np.argmax(stage >= done) / fps) if done else 0.0
            w.writerow([e, round(t, 3), done, "closed-loop rollout"])


def render_qpos(task: str, qpos: np.ndarray, hw: tuple[int, int], camera: str = "top"):
    """Frames [n, H, W, 3] of one camera for a recorded qpos trajectory."""
    spec = scene.get_task(task)
    model = scene.load_model(spec, "joint")
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, *hw)
    flags = renderer.scene.flags
    flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
    flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
    out = []
    try:
        for q in qpos:
            data.qpos[:] = q
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera=camera)
            out.append(renderer.render())
    finally:
        renderer.close()
    return np.stack(out) if out else np.zeros((0, *hw, 3), np.uint8)


__all__ = [
    "ARMS",
    "ENV_STATE",
    "Trial",
    "bad_frames",
    "initial_conditions",
    "policy_dataset",
    "policy_features",
    "render_qpos",
    "run_trials",
    "still_after",
    "write_rollouts",
]
