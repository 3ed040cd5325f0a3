"""One benchmark dataset from a seed: draw the episode kinds, simulate each, write them.

Episodes are independent (each has its own plan from the seed and its index, and its own MjData),
so `workers > 1` simulates and renders them in worker processes, each with its own MuJoCo scenes
and EGL context (spawned, not forked: a forked GL context is not safe), while this process feeds
lerobot's writer in episode order: the dataset is the same, byte for byte but for the timings of
sim.json's report, as the one of a single process.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import platform
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import mujoco

from features.sim import episodes as E
from features.sim import physics, scene, truth
from features.sim.writer import FORMAT, FORMAT_VERSION, prepare_out, report_line, write_dataset

__all__ = ["default_workers", "generate", "parse_mix", "prepare_out", "report_line"]
parse_mix = E.parse_mix


def default_workers() -> int:
    """Worker processes by default: one per CPU this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


# One worker process's scenes and cameras, made once by _init_worker.
_WORKER: tuple[physics.Sim, Callable[[str], int]] | None = None


def _init_worker(task: str, frame_steps: int, camera_hw: tuple[int, int]) -> None:
    global _WORKER
    from vfjax.formats.stages import get_task

    _WORKER = physics.Sim(scene.get_task(task), frame_steps, camera_hw), get_task(task).match


def _run_in_worker(task: str, kind: str, seed: int, index: int, max_s: float) -> E.Episode:
    assert _WORKER is not None, "worker not initialised"
    sim, match = _WORKER
    return E.run_episode(sim, kind, E.make_plan(task, kind, seed, index, max_s), index, match)


def generate(
    task: str,
    out: Path,
    episodes: int,
    seed: int = 0,
    mix: dict[str, float] | None = None,
    fps: int = 10,
    camera_hw: tuple[int, int] = (240, 320),
    max_s: float = E.MAX_S,
    vcodec: str = "libsvtav1",
    progress: Callable[[int, int, str], None] | None = None,
    force: bool = False,
    workers: int = 1,
) -> dict:
    """Simulate and write `episodes` episodes; returns the report (also in sim.json). `force`:
    replace a dataset at `out` once the new one is complete. `workers`: processes that simulate
    and render (1: this process; more: at most `workers + 1` episodes' frames held at once)."""
    from vfjax.formats.stages import get_task

    spec = scene.get_task(task)
    if round(50 / fps) * fps != 50:
        raise ValueError(f"fps {fps} does not divide the 50 Hz control rate")
    frame_steps = 50 // fps
    mix = mix or dict(E.DEFAULT_MIX)
    if task != "transfer-cube" and mix.get("freeze", 0) > 0:
        raise ValueError(f"the freeze kind is defined for transfer-cube only, not {task}")
    kinds = E.assign_kinds(episodes, mix, E.kinds_rng(seed))
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    workers = min(workers, episodes)

    def run() -> Iterator[E.Episode]:
        match = get_task(task).match
        sim = physics.Sim(spec, frame_steps, camera_hw)
        try:
            for i, kind in enumerate(kinds):
                plan = E.make_plan(task, kind, seed, i, max_s)
                yield E.run_episode(sim, kind, plan, i, match)
        finally:
            sim.close()

    def run_parallel() -> Iterator[E.Episode]:
        pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(task, frame_steps, camera_hw),
        )
        pending: deque = deque()
        todo = iter(enumerate(kinds))
        try:
            # One episode queued beyond the busy workers keeps them fed; the frames of at most
            # `workers + 1` episodes wait here for the writer.
            for i, kind in todo:
                pending.append(pool.submit(_run_in_worker, task, kind, seed, i, max_s))
                if len(pending) > workers:
                    break
            while pending:
                ep = pending.popleft().result()
                nxt = next(todo, None)
                if nxt is not None:
                    pending.append(pool.submit(_run_in_worker, task, nxt[1], seed, nxt[0], max_s))
                yield ep
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    def done(ep: E.Episode) -> None:
        if progress is not None:
            t = ep.truth
            what = t.reason or "-"
            progress(
                ep.index + 1,
                episodes,
                f"{ep.kind:8s} {t.outcome:7s} {ep.duration_s:5.1f} s  "
                f"physics {ep.physics_s:4.1f} s render {ep.render_s:4.1f} s  {what}",
            )

    header = {
        "format": {"name": FORMAT, "version": FORMAT_VERSION},
        "task": task,
        "seed": seed,
        "episodes_requested": episodes,
        "mix": mix,
        "fps": fps,
        "control_hz": round(1 / scene.DT),
        "camera_hw": list(camera_hw),
        "cameras": scene.CAMERAS,
        "max_s": max_s,
        "vcodec": vcodec,
        "stage_reward": {
            "source": "gym-aloha per-step reward, debounced",
            "enter_s": truth.ENTER_S,
            "leave_s": truth.LEAVE_S,
        },
        "physics": {
            "mujoco": mujoco.__version__,
            "weld_torquescale": scene.WELD_TORQUESCALE,
            "multiccd": "disabled",
        },
        "machine": platform.machine(),
    }
    with contextlib.closing(run() if workers == 1 else run_parallel()) as in_order:
        return write_dataset(out, task, in_order, fps, camera_hw, vcodec, header, done, force)
