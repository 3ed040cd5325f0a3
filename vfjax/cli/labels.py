"""`vf labels show` and `vf labels plot`: the per-frame labels of synthetic episodes."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from vfjax.cli.errors import check
from vfjax.config import SHAPE_NAMES, LabelConfig, shape_index

labels_app = typer.Typer(
    help="The per-frame labels: inspect and plot the label shapes.", no_args_is_help=True
)


@labels_app.command("show")
def labels_show(
    frames: Annotated[int, typer.Option(help="Number of sampled frames N in the episode.")],
    n_stages: Annotated[int, typer.Option(help="Number of task stages N_s.")],
    stages_done: Annotated[
        int | None,
        typer.Option(help="Stages completed before the failure (s_fail); omit for a success."),
    ] = None,
    shape: Annotated[
        str,
        typer.Option(help=f"Failure shape: {', '.join(SHAPE_NAMES[:-1])} or {SHAPE_NAMES[-1]}."),
    ] = LabelConfig.shape,
    gamma: Annotated[float, typer.Option(help="Horizon discount per sample.")] = LabelConfig.gamma,
    rho: Annotated[
        float, typer.Option(help="C-late's late fraction of the window.")
    ] = LabelConfig.rho,
) -> None:
    """Print the per-frame V_mc of one synthetic episode as CSV (header `k,v_mc`).

    Example (a failure after two of six stages, the cliff shape):

        vf labels show --frames 60 --n-stages 6 --stages-done 2 --shape cliff
    """
    check(frames >= 1, f"--frames must be >= 1, got {frames}")
    check(n_stages >= 1, f"--n-stages must be >= 1, got {n_stages}")
    check(
        stages_done is None or 0 <= stages_done <= n_stages,
        f"--stages-done must be in [0, {n_stages}], got {stages_done}",
    )
    check(0.0 < gamma < 1.0, f"--gamma must be in (0, 1), got {gamma}")
    shape_index(shape)  # a typo answers before jax loads
    import numpy as np

    from vfjax import labels as L

    params = L.LabelParams.create(shape=shape, gamma=gamma, rho=rho)
    ep = L.synthetic_episode(frames, n_stages, stages_done)
    v = np.asarray(L.episode_labels(ep, params).v_mc, dtype=np.float64)
    lines = ["k,v_mc"] + [f"{k},{x:.7g}" for k, x in enumerate(v)]
    sys.stdout.write("\n".join(lines) + "\n")


@labels_app.command("plot")
def labels_plot(
    out: Annotated[Path, typer.Option(help="PNG file to write.")],
    frames: Annotated[
        int,
        typer.Option(help="Sampled frames per episode (133 reproduces the paper's figure peaks)."),
    ] = 133,
    n_stages: Annotated[int, typer.Option(help="Number of task stages N_s.")] = 6,
    gamma: Annotated[float, typer.Option(help="Horizon discount per sample.")] = 0.99,
    force: Annotated[bool, typer.Option(help="Overwrite an existing file.")] = False,
) -> None:
    """Draw the paper's label figures: gamma panel, success, the five failure shapes.

    Example:

        vf labels plot --out labels.png
    """
    check(force or not out.exists(), f"{out} exists; pass --force to overwrite it")
    check(
        n_stages >= 4 and frames >= 2,
        "the figure draws failures at stages 1, 2 and 4: needs --n-stages >= 4, --frames >= 2",
    )
    from vfjax.plots import plot_label_shapes

    plot_label_shapes(out, frames=frames, n_stages=n_stages, gamma=gamma)
    typer.echo(f"wrote {out}")
