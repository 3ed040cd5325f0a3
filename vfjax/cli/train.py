"""`vf train` and `vf sweep`: ValueFormer on a feature store, one run or a named grid of runs."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vfjax.cli.annotations import task_stages
from vfjax.cli.config import SetOverrides

AnnotationDirs = Annotated[
    list[Path] | None,
    typer.Option(
        help="Annotation directory of each source dataset, in the store's order "
        "(default: each dataset's annotations/ folder)."
    ),
]


def _store_inputs(store, config, set_, task_file, annotations):
    """(store, config, task stages, annotations) for training on a feature store.

    The store fixes the input widths; the configuration fixes everything else. Episodes of
    unknown outcome get no annotation and are reported by `vfjax.data.describe`.
    """
    from vfjax.config import get_config, override
    from vfjax.data import store_annotations
    from vfjax.formats.store import open_store

    fs = open_store(store)
    widths = [
        f"model.n_views={fs.n_views}",
        f"model.view_dim={fs.view_dim}",
        f"model.state_dim={fs.meta['state_dim']}",
    ]
    cfg = override(get_config(config), widths + (set_ or []))
    stages = task_stages(cfg.data.task, task_file)
    anns, _ = store_annotations(fs, stages, annotations)
    return fs, cfg, stages, anns


def train(
    store: Annotated[
        str, typer.Argument(help="Feature store written by `vf extract` (path or URL).")
    ],
    out: Annotated[
        Path, typer.Option(help="Run directory to write (checkpoints, config, history).")
    ],
    config: Annotated[
        str, typer.Option(help="Named configuration (`vf config list`).")
    ] = "paper-main",
    set_: SetOverrides = None,
    annotations: AnnotationDirs = None,
    task_file: Annotated[
        Path | None,
        typer.Option(help="Stage vocabulary as TOML (default: the config's data.task)."),
    ] = None,
    val_episode: Annotated[
        list[int] | None,
        typer.Option(help="Store episode to validate on, repeatable (default: a seeded split)."),
    ] = None,
    resume: Annotated[
        bool, typer.Option(help="Continue the run in --out from its checkpoint.")
    ] = False,
    force: Annotated[
        bool, typer.Option(help="Delete an existing run in --out and start over.")
    ] = False,
) -> None:
    """Train ValueFormer on a feature store: both heads, early stopping, the best checkpoint kept."""
    from vfjax.data import build_train_data, describe, load_corpus
    from vfjax.run import fit
    from vfjax.rundir import run_assets
    from vfjax.train import HParams, stack_members

    fs, cfg, stages, anns = _store_inputs(store, config, set_, task_file, annotations)
    typer.echo(
        f"store {store}: {fs.n_rows} rows, {fs.n_episodes} episodes; encoder: {fs.provenance()}"
    )
    corpus = load_corpus(fs)
    data, split = build_train_data(
        corpus, anns, cfg, stages.n_stages, val_episodes=val_episode or ()
    )
    typer.echo(f"config {cfg.name}: {describe(split)}")
    result = fit(
        cfg,
        data,
        split,
        stack_members([HParams.from_config(cfg)]),
        out,
        resume=resume,
        force=force,
        assets=run_assets(fs, stages, store, annotations),
    )
    typer.echo(
        f"best val MSE {result.best_val_mse[0]:.5f} at epoch {result.best_epoch[0]} of "
        f"{result.epochs_run}; run in {result.run_dir}"
    )


def _named_sweep(name: str, sweep_file: Path | None):
    """A sweep from the package's registry (`vfjax.sweeps.SWEEPS`), or from a Python file of
    the user's that defines a SWEEPS dict (no jax imported either way)."""
    import importlib.util

    from vfjax.cli.errors import ArgumentError
    from vfjax.sweeps import get_sweep

    if sweep_file is None:
        return get_sweep(name)
    if not sweep_file.is_file():
        raise ArgumentError(f"{sweep_file}: no sweep file")
    spec = importlib.util.spec_from_file_location("vf_user_sweeps", sweep_file)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return get_sweep(name, module.SWEEPS, str(sweep_file))


def sweep(
    store: Annotated[str, typer.Argument(help="Feature store written by `vf extract`.")],
    out: Annotated[
        Path,
        typer.Option(
            help="Sweep directory (one run per group and chunk, results.csv, results.md)."
        ),
    ],
    sweep_name: Annotated[
        str,
        typer.Option(
            "--sweep", help="label-ablation, seq-len, seeds, hil-grid, or one of --sweep-file."
        ),
    ],
    config: Annotated[
        str | None, typer.Option(help="Base configuration (default: the sweep's own).")
    ] = None,
    set_: SetOverrides = None,
    sweep_file: Annotated[
        Path | None, typer.Option(help="Python file with a SWEEPS dict of vfjax.sweep.Sweep.")
    ] = None,
    chunk: Annotated[int, typer.Option(help="At most this many members per program.")] = 16,
    annotations: AnnotationDirs = None,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted sweep.")] = False,
    force: Annotated[bool, typer.Option(help="Delete an existing sweep in --out first.")] = False,
) -> None:
    """Train a named grid of members, one vmapped program per static shape."""
    spec = _named_sweep(sweep_name, sweep_file)  # before the JAX core loads
    from vfjax.data import load_corpus
    from vfjax.run import RunExistsError
    from vfjax.rundir import run_assets
    from vfjax.sweep import run_sweep

    fs, cfg, stages, anns = _store_inputs(store, config or spec.base, set_, None, annotations)
    if out.exists() and any(out.iterdir()) and not (resume or force):
        raise RunExistsError(f"{out} exists; pass --resume to continue it or --force to start over")
    rows = run_sweep(
        spec,
        cfg,
        load_corpus(fs),
        anns,
        stages.n_stages,
        out,
        chunk=chunk,
        resume=resume,
        force=force,
        assets=run_assets(fs, stages, store, annotations),
    )
    typer.echo(f"{len(rows)} members; results in {out / 'results.md'}")
