"""`vf sim`: generate a simulated ALOHA benchmark dataset (typer signatures only at top level).

MuJoCo, lerobot and torch are imported inside the command, so `vf --help` stays fast and works on
an install without the sim extra.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from vfjax.cli.errors import check

TASKS = ("transfer-cube", "insertion")
# features.sim.episodes.DEFAULT_MIX as the flag spells it (tests/test_cli.py compares the two).
DEFAULT_MIX = "expert=2,clean=2,retry=2,collapse=2,stuck=1,takeover=2"
FPS_CHOICES = (1, 2, 5, 10, 25, 50)  # the 50 Hz control rate divided by a whole number


def sim(
    task: Annotated[str, typer.Option(help="The ALOHA task: transfer-cube or insertion.")],
    out: Annotated[Path, typer.Option(help="The LeRobot dataset directory to write.")],
    episodes: Annotated[int, typer.Option(help="Number of episodes.")] = 40,
    seed: Annotated[
        int, typer.Option(help="Seed of the whole set: object poses, kinds, perturbations.")
    ] = 0,
    mix: Annotated[
        str,
        typer.Option(
            help="Weights of the episode kinds, kind=weight,... over expert, clean, retry, "
            "collapse, stuck, takeover, slow-takeover and freeze (left out: 0; slow-takeover=1 "
            "makes a HIL set like the paper's; freeze, transfer-cube only, a post-lift freeze "
            "where the cube starts at x >= 0.10 m, docs/sim.md)."
        ),
    ] = DEFAULT_MIX,
    fps: Annotated[
        int,
        typer.Option(
            help="Dataset frame rate; physics and control run at 50 Hz. 1, 2, 5, 10, 25 or 50."
        ),
    ] = 10,
    height: Annotated[int, typer.Option(help="Camera image height in px (at most 480).")] = 240,
    width: Annotated[int, typer.Option(help="Camera image width in px (at most 640).")] = 320,
    max_s: Annotated[
        float,
        typer.Option(help="Time limit of an episode in seconds (a stuck one runs this long)."),
    ] = 36.0,
    vcodec: Annotated[
        str, typer.Option(help="Video codec of lerobot's encoder: libsvtav1 (its default) or h264.")
    ] = "libsvtav1",
    force: Annotated[
        bool,
        typer.Option(help="Replace an existing dataset at --out (once the new one is complete)."),
    ] = False,
    workers: Annotated[
        int,
        typer.Option(
            help="Processes that simulate and render episodes in parallel (the dataset is the "
            "same for any number); 0: one per CPU."
        ),
    ] = 0,
) -> None:
    """Simulate ALOHA episodes with real failures, retries and takeovers into a LeRobot dataset.

    The dataset is LeRobot v3.0, with its ground-truth annotations beside it (docs/sim.md).
    Example:

        vf sim --task transfer-cube --episodes 40 --out data/sim-transfer-cube
    """
    for name in ("HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE"):
        os.environ.setdefault(name, "1")  # nothing is fetched from a hub, ever
    os.environ.setdefault("SVT_LOG", "1")  # the AV1 encoder's banner, per episode and camera
    check(task in TASKS, f"--task must be one of {', '.join(TASKS)}, not {task!r}")
    check(episodes >= 1, f"--episodes must be >= 1, got {episodes}")
    check(
        fps in FPS_CHOICES,
        f"--fps must divide the 50 Hz control rate: one of {FPS_CHOICES}, got {fps}",
    )
    check(
        16 <= height <= 480 and 16 <= width <= 640,
        f"--height/--width must be within 16..480 and 16..640, got {height}x{width}",
    )
    # the clean scripts take up to 24.5 s
    check(25.0 <= max_s <= 120.0, f"--max-s must be within 25 to 120 s, got {max_s}")
    check(vcodec in ("libsvtav1", "h264"), f"--vcodec must be libsvtav1 or h264, not {vcodec!r}")
    check(workers >= 0, f"--workers must be >= 0 (0: one per CPU), got {workers}")

    import datasets
    from tqdm import tqdm

    from features.sim import generate

    datasets.disable_progress_bars()  # one per saved episode; the episode lines say enough

    kinds_mix = generate.parse_mix(mix)
    generate.prepare_out(out, force)
    workers = min(workers or generate.default_workers(), episodes)
    typer.echo(f"simulating with {workers} worker process(es)", err=True)

    t0 = time.perf_counter()
    # A line per episode always; the bar below them only on a terminal.
    bar = tqdm(
        total=episodes, desc=f"sim {task}", unit="episode", disable=None, file=sys.stderr,
        dynamic_ncols=True,
    )  # fmt: skip

    def progress(done: int, total: int, line: str) -> None:
        bar.write(f"[{done:>{len(str(total))}}/{total}] {line}", file=sys.stderr)
        bar.update()

    rep = generate.generate(
        task=task,
        out=out,
        episodes=episodes,
        seed=seed,
        mix=kinds_mix,
        fps=fps,
        camera_hw=(height, width),
        max_s=max_s,
        vcodec=vcodec,
        progress=progress,
        force=force,
        workers=workers,
    )
    bar.close()
    typer.echo(generate.report_line(rep))
    typer.echo(f"wrote {out} in {time.perf_counter() - t0:.0f} s", err=True)
    sys.stdout.flush()
