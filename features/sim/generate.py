"""One benchmark dataset from a seed: draw the episode kinds, simulate each, write them."""

from __future__ import annotations

import platform
from collections.abc import Callable, Iterator
from pathlib import Path

import mujoco

from features.sim import episodes as E
from features.sim import physics, scene, truth
from features.sim.writer import FORMAT, FORMAT_VERSION, prepare_out, report_line, write_dataset

__all__ = ["generate", "parse_mix", "prepare_out", "report_line"]
parse_mix = E.parse_mix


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
) -> dict:
    """Simulate and write `episodes` episodes; returns the report (also in sim.json). `force`:
    replace a dataset at `out` once the new one is complete."""
    from vfjax.formats.stages import get_task

    spec = scene.get_task(task)
    if round(50 / fps) * fps != 50:
        raise ValueError(f"fps {fps} does not divide the 50 Hz control rate")
    frame_steps = 50 // fps
    mix = mix or dict(E.DEFAULT_MIX)
    kinds = E.assign_kinds(episodes, mix, E.kinds_rng(seed))
    match = get_task(task).match
    sim = physics.Sim(spec, frame_steps, camera_hw)

    def run() -> Iterator[E.Episode]:
        for i, kind in enumerate(kinds):
            plan = E.make_plan(task, kind, seed, i, max_s)
            yield E.run_episode(sim, kind, plan, i, match)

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
    try:
        return write_dataset(out, task, run(), fps, camera_hw, vcodec, header, done, force)
    finally:
        sim.close()
