"""Writing a simulated benchmark: the LeRobot v3.0 dataset (lerobot's own writer) and its ground
truth in the project's annotation formats, beside it in DATASET/annotations/.

DATASET/
  meta/ data/ videos/          LeRobot v3.0, three cameras, state, action, next.reward,
                               next.success, intervention
  annotations/failures.csv     single-point table: failure time and reason (vfjax.formats.annotations)
  annotations/intervals.csv    multi-interval table: outcome and every mistake interval
  annotations/severity.csv     per-interval severities
  annotations/episodes.csv     episode, outcome, source, kind
  annotations/sim.json         the generator's record: plans, stage times, the clean
                               counterfactual's stage times, mistakes, the report

The whole dataset is written in a temporary sibling directory (`.DATASET.partial-PID`) and
renamed into place at the end, so an interrupted run leaves nothing at DATASET that looks
complete. With `force`, an existing dataset is replaced only then (moved aside to
`.DATASET.replaced-PID`, the new one renamed into its place, the old one deleted), so a run killed
before the end leaves the old dataset as it was. A killed run's siblings are removed by the next
run of the same DATASET (an old dataset a kill left aside between the two renames is put back).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import shutil
import time
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from features.scheduling import normal_scheduling
from features.sim import scene
from features.sim.episodes import KINDS, Episode
from vfjax.formats.annotations import ANNOTATIONS_DIR, EPISODE_SOURCES_CSV

FORMAT = "vfjax-sim"
FORMAT_VERSION = 1
# the table extraction reads each episode's source from: its names are the formats layer's
ANNOTATIONS, EPISODES_CSV = ANNOTATIONS_DIR, EPISODE_SOURCES_CSV
SIM_JSON = "sim.json"
ROBOT_TYPE = "aloha"
JOINT_NAMES = [
    f"{arm}_{joint}"
    for arm in ("left", "right")
    for joint in (
        "waist",
        "shoulder",
        "elbow",
        "forearm_roll",
        "wrist_angle",
        "wrist_rotate",
        "gripper",
    )
]


def features(height: int, width: int) -> dict:
    """The dataset's LeRobot features."""
    out = {
        f"observation.images.{key}": {
            "dtype": "video",
            "shape": (height, width, 3),
            "names": ["height", "width", "channels"],
        }
        for key in scene.CAMERAS
    }
    out["observation.state"] = {"dtype": "float32", "shape": (14,), "names": JOINT_NAMES}
    out["action"] = {"dtype": "float32", "shape": (14,), "names": JOINT_NAMES}
    out["next.reward"] = {"dtype": "float32", "shape": (1,), "names": None}
    out["next.success"] = {"dtype": "bool", "shape": (1,), "names": None}
    out["intervention"] = {"dtype": "bool", "shape": (1,), "names": None}
    return out


def prepare_out(out: Path, force: bool) -> None:
    """Refuse to replace an existing path unless `force`; with it, replace only what looks like
    a dataset (a LeRobot meta/info.json inside) or an empty directory (at the end of the run:
    write_dataset). A killed run's leftovers beside `out` are cleaned up first."""
    _clean_siblings(out)
    if not out.exists():
        return
    if not force:
        raise FileExistsError(f"{out} already exists; pass --force to replace it")
    if out.is_dir() and ((out / "meta" / "info.json").is_file() or not any(out.iterdir())):
        return
    raise FileExistsError(
        f"{out} exists and is not a LeRobot dataset; not deleting it even with --force"
    )


PARTIAL, REPLACED = "partial", "replaced"  # `.DATASET.partial-PID`, `.DATASET.replaced-PID`


def _sibling(out: Path, what: str, pid: int) -> Path:
    return out.parent / f".{out.name}.{what}-{pid}"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _clean_siblings(out: Path) -> None:
    """Remove what killed runs of `out` left beside it; an old dataset moved aside by a run
    killed between its two renames goes back to `out` first (nothing finished is lost)."""
    if not out.parent.is_dir():
        return
    for what in (REPLACED, PARTIAL):
        for p in sorted(out.parent.glob(f".{out.name}.{what}-*")):
            pid = p.name.rsplit("-", 1)[1]
            if not pid.isdigit() or _alive(int(pid)):
                continue
            if what == REPLACED and not out.exists():
                os.rename(p, out)
            else:
                shutil.rmtree(p, ignore_errors=True)


def _plain(x):
    """JSON-ready copy of dataclasses, numpy values and tuples."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {
            "type": type(x).__name__,
            **{f.name: _plain(getattr(x, f.name)) for f in dataclasses.fields(x)},
        }
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return [_plain(v) for v in x.tolist()]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float):
        return round(x, 6)
    return x


def episode_record(ep: Episode) -> dict:
    t = ep.truth
    return {
        "episode": ep.index,
        "kind": ep.kind,
        "source": ep.source,
        "outcome": t.outcome,
        "stages_done": t.stages_done,
        "frames": ep.n_frames,
        "duration_s": round(ep.duration_s, 3),
        "stage_times": t.stage_times,
        "clean_stage_times": ep.clean_stage_times,
        "t_fail": t.t_fail,
        "reason": t.reason,
        "explained": t.explained,
        "intervals": t.intervals,
        "takeovers": t.takeovers,
        "mistakes": [
            {
                "cause": m.cause,
                "start_s": round(m.start * scene.DT, 3),
                "end_s": None if m.end is None else round(m.end * scene.DT, 3),
                "arm": m.arm,
                "object": m.obj,
                "takeover": None
                if m.takeover is None
                else [round(s * scene.DT, 3) for s in m.takeover],
            }
            for m in t.mistakes
        ],
        "plan": {
            "objects": ep.plan.objects,
            "perturbations": ep.plan.perturbations,
            "expert": ep.plan.expert,
            "style_seed": ep.plan.style_seed,
            "max_s": ep.plan.max_s,
        },
    }


def write_ground_truth(root: Path, task: str, records: list[dict], header: dict) -> None:
    """The annotation tables (validated by vfjax.formats.annotations), episodes.csv and sim.json."""
    from vfjax.formats import annotations as A
    from vfjax.formats.stages import get_task

    directory = root / ANNOTATIONS
    directory.mkdir(parents=True, exist_ok=True)
    infos = {
        r["episode"]: A.EpisodeInfo(r["episode"], r["duration_s"], r["outcome"], r["source"])
        for r in records
    }
    annotations = {
        r["episode"]: A.EpisodeAnnotation(
            episode=r["episode"],
            outcome=r["outcome"],
            stages_done=None,  # left for the keyword matcher to read from the reason
            t_fail=r["t_fail"],
            intervals=tuple(A.Interval(a, z, sev) for a, z, sev in r["intervals"]),
            reason=r["reason"],
        )
        for r in records
    }
    A.write_annotations(directory, annotations, infos, get_task(task))
    with (directory / EPISODES_CSV).open("w", encoding="utf-8", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(["episode", "outcome", "source", "kind"])
        for r in records:
            w.writerow([r["episode"], r["outcome"], r["source"], r["kind"]])
    body = {**header, "episodes": records}
    (directory / SIM_JSON).write_text(json.dumps(_plain(body), indent=1) + "\n", encoding="utf-8")


def report(
    task: str, records: list[dict], frames_rendered: int, render_s: float, total_s: float
) -> dict:
    kinds = [k for k in KINDS if any(r["kind"] == k for r in records)]
    per_kind = {}
    for k in kinds:
        rs = [r for r in records if r["kind"] == k]
        per_kind[k] = {
            "episodes": len(rs),
            "successes": sum(r["outcome"] == "success" for r in rs),
            "mean_length_s": round(float(np.mean([r["duration_s"] for r in rs])), 2),
        }
    n = len(records)
    return {
        "task": task,
        "episodes": n,
        "per_kind": per_kind,
        "successes": sum(r["outcome"] == "success" for r in records),
        "mean_length_s": round(float(np.mean([r["duration_s"] for r in records])), 2) if n else 0.0,
        "unexplained_failures": sum(not r["explained"] for r in records),
        "frames": frames_rendered,
        "render_s": round(render_s, 1),
        "render_fps": round(frames_rendered / render_s, 1) if render_s else None,
        "total_s": round(total_s, 1),
    }


def report_line(rep: dict) -> str:
    kinds = ", ".join(f"{k} {v['successes']}/{v['episodes']}" for k, v in rep["per_kind"].items())
    n = rep["episodes"]
    rate = f"{100 * rep['successes'] / n:.0f}%" if n else "-"
    return (
        f"{rep['task']}: {n} episodes (successes per kind: {kinds}); success rate "
        f"{rep['successes']}/{n} ({rate}); mean length {rep['mean_length_s']} s; rendered "
        f"{rep['frames']} frames x {len(scene.CAMERAS)} cameras at {rep['render_fps']} frames/s; "
        f"total {rep['total_s']} s"
    )


def _add_episode(ds, ep: Episode, task_string: str) -> None:
    for k in range(ep.n_frames):
        frame = {f"observation.images.{key}": img for key, img in ep.frames[k].items()}
        frame.update(
            {
                "observation.state": ep.state[k],
                "action": ep.action[k],
                "next.reward": ep.reward[k : k + 1],
                "next.success": ep.success[k : k + 1],
                "intervention": ep.intervention[k : k + 1],
                "task": task_string,
            }
        )
        ds.add_frame(frame)
    ds.save_episode()


def write_dataset(
    out: Path,
    task: str,
    episodes: Iterable[Episode],
    fps: int,
    camera_hw: tuple[int, int],
    vcodec: str,
    header: dict,
    on_episode: Callable[[Episode], None] | None = None,
    force: bool = False,
) -> dict:
    """Write every episode that `episodes` yields with lerobot's LeRobotDataset, then the ground
    truth; returns the report. `out` must not exist unless `force` (see prepare_out)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    prepare_out(out, force=force)
    spec = scene.get_task(task)
    tmp = _sibling(out, PARTIAL, os.getpid())
    if tmp.exists():
        shutil.rmtree(tmp)
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    # lerobot's SVT-AV1 encoder, as root, would leave this process's threads real-time
    with warnings.catch_warnings(), normal_scheduling():
        # lerobot's statistics histogram the bool columns and warn once per episode
        warnings.filterwarnings("ignore", "Converting input from bool", RuntimeWarning)
        try:
            ds = LeRobotDataset.create(
                repo_id=f"vfjax/sim-{task}",
                fps=fps,
                features=features(*camera_hw),
                root=tmp,
                robot_type=ROBOT_TYPE,
                use_videos=True,
                vcodec=vcodec,
                # Frames go straight to the encoder threads (no PNG round trip). The queue is made
                # big enough never to fill: a full one drops frames rather than wait.
                streaming_encoding=True,
                encoder_queue_maxsize=100_000,
            )
            records, frames, render_s = [], 0, 0.0
            for ep in episodes:
                _add_episode(ds, ep, spec.task_string)
                records.append(episode_record(ep))
                frames += ep.n_frames
                render_s += ep.render_s
                if on_episode is not None:
                    on_episode(ep)
                ep.frames.clear()  # the images are in the encoder's files now
            ds.finalize()
            rep = report(task, records, frames, render_s, time.perf_counter() - t0)
            write_ground_truth(tmp, task, records, {**header, "report": rep})
            _put_in_place(tmp, out)
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
    return rep


def _put_in_place(tmp: Path, out: Path) -> None:
    """Rename the finished dataset `tmp` to `out`; an old dataset there (force) is moved aside
    first and deleted after."""
    from vfjax.formats.atomic import fsync_dir

    aside = None
    if out.exists():
        aside = _sibling(out, REPLACED, os.getpid())
        os.rename(out, aside)
    os.rename(tmp, out)
    fsync_dir(out.parent)
    if aside is not None:
        shutil.rmtree(aside)
