"""`vf train` and `vf sweep`: ValueFormer on a feature store, one run or a named grid of runs."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vfjax.cli.annotations import TaskFile, task_stages
from vfjax.cli.config import SetOverrides
from vfjax.cli.errors import check
from vfjax.config import matmul_env

AnnotationDirs = Annotated[
    list[Path] | None,
    typer.Option(
        help="Annotation directory of each source dataset, in the store's order "
        "(default: each dataset's annotations/ folder)."
    ),
]
ValEpisodes = Annotated[
    list[int] | None,
    typer.Option(help="Store episode to validate on, repeatable (default: a seeded split)."),
]
TensorBoard = Annotated[
    bool,
    typer.Option(
        help="Write each member's curves as TensorBoard event files (RUN/tensorboard/member-K/; "
        "open with `tensorboard --logdir RUN`)."
    ),
]
Wandb = Annotated[
    bool,
    typer.Option(
        help="Also log each member to Weights & Biases: offline into RUN/wandb/ unless "
        "WANDB_MODE says otherwise (`wandb sync` uploads it later)."
    ),
]


def _logs(tensorboard: bool, wandb: bool):
    """The run's curves (vfjax.curves.Logs); --wandb answers at once if wandb is missing."""
    from vfjax.curves import Logs

    if wandb:
        import importlib.util

        check(
            importlib.util.find_spec("wandb") is not None,
            "--wandb needs the wandb package: pip install 'vfjax[jax,wandb]'",
        )
    return Logs(tensorboard=tensorboard, wandb=wandb)


def _where_logs(out: Path, logs, runs: str) -> None:
    """Where the curves went; `runs`: the run directories below `out` ("" for a single run)."""
    from vfjax.curves import wandb_mode
    from vfjax.rundir import WANDB_DIR

    if logs.tensorboard:
        typer.echo(f"curves: tensorboard --logdir {out}")
    if logs.wandb:
        mode, where = wandb_mode(), out / runs / WANDB_DIR
        later = mode in ("offline", "dryrun")
        typer.echo(f"W&B ({mode}): {where}" + (f"; upload: wandb sync {where}/offline-*" * later))


def _store_inputs(store, config, set_, task_file, annotations):
    """(store, config, task stages, annotations) for training on a feature store.

    The store fixes the input widths; the configuration fixes everything else. The task is
    --task-file's, else the one the annotation directories declare (their task.toml), else the
    configuration's `data.task`. Episodes of unknown outcome get no annotation and are reported
    by `vfjax.data.describe`.
    """
    from vfjax.config import get_config, override
    from vfjax.formats.stages import load_task
    from vfjax.formats.store import open_store

    base = get_config(config)  # a typo, or a missing task file, answers before the store opens
    given = load_task(task_file) if task_file is not None else None
    fs = open_store(store)
    widths = [
        f"model.n_views={fs.n_views}",
        f"model.view_dim={fs.view_dim}",
        f"model.state_dim={fs.meta['state_dim']}",
    ]
    cfg = override(base, widths + (set_ or []))
    dirs = annotations or [Path(src["root"]) / "annotations" for src in fs.meta["sources"]]
    stages = given or task_stages(None, None, dirs, default=cfg.data.task)
    typer.echo(f"task {stages.name!r}: {', '.join(stages.stages)}")
    from vfjax.data import store_annotations  # jax from here on

    anns, _ = store_annotations(fs, stages, annotations)
    return fs, cfg, stages, anns


def _quiet_orbax() -> None:
    """Orbax reports a failed background write (a full disk) on absl's ERROR log, a traceback
    per thread, and raises it too: the command prints it once, as one line
    (`vfjax.cli.errors`), so the log's copies are not shown."""
    import logging

    logging.getLogger("absl").setLevel(logging.CRITICAL)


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
    task_file: TaskFile = None,
    val_episode: ValEpisodes = None,
    resume: Annotated[
        bool, typer.Option(help="Continue the run in --out from its checkpoint.")
    ] = False,
    force: Annotated[
        bool, typer.Option(help="Delete an existing run in --out and start over.")
    ] = False,
    tensorboard: TensorBoard = True,
    wandb: Wandb = False,
) -> None:
    """Train ValueFormer on a feature store: both heads, early stopping, the best checkpoint kept.

    The run keeps its configuration, its task and where its inputs are, so `vf eval RUN`,
    `vf weights RUN` and `vf export RUN` need nothing else. Example:

        vf train STORE --out runs/main --config paper-live --task-file task.toml
    """
    matmul_env()  # a bad VFJAX_MATMUL is refused before any data is read
    _quiet_orbax()
    logs = _logs(tensorboard, wandb)
    fs, cfg, stages, anns = _store_inputs(store, config, set_, task_file, annotations)
    from vfjax.data import (
        build_train_data,
        describe,
        describe_groups,
        describe_supervision,
        load_corpus,
    )
    from vfjax.run import fit
    from vfjax.rundir import run_assets
    from vfjax.train import HParams, stack_members

    typer.echo(
        f"store {store}: {fs.n_rows} rows, {fs.n_episodes} episodes; encoder: {fs.provenance()}"
    )
    corpus = load_corpus(fs)
    data, split = build_train_data(
        corpus, anns, cfg, stages.n_stages, val_episodes=val_episode or ()
    )
    typer.echo(f"config {cfg.name}: {describe(split)}")
    typer.echo(describe_supervision(cfg, corpus, anns))
    typer.echo(describe_groups(corpus, anns))
    result = fit(
        cfg,
        data,
        split,
        stack_members([HParams.from_config(cfg)]),
        out,
        resume=resume,
        force=force,
        assets=run_assets(fs, stages, store, annotations),
        logs=logs,
    )
    kept = (
        f"best val MSE {result.best_val_mse[0]:.5f}"
        if result.select_on == "val_mse"
        else f"best {result.select_on} {result.best_score[0]:.5f} (checkpoints kept by it)"
    )
    typer.echo(
        f"{kept} at epoch {result.best_epoch[0]} of {result.epochs_run}; run in {result.run_dir}"
    )
    _where_logs(result.run_dir, logs, "")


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
        Path | None, typer.Option(help="Python file with a SWEEPS dict of vfjax.sweeps.Sweep.")
    ] = None,
    chunk: Annotated[int, typer.Option(help="At most this many members per program.")] = 16,
    annotations: AnnotationDirs = None,
    task_file: TaskFile = None,
    val_episode: ValEpisodes = None,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted sweep.")] = False,
    force: Annotated[bool, typer.Option(help="Delete an existing sweep in --out first.")] = False,
    tensorboard: TensorBoard = True,
    wandb: Wandb = False,
    distributed: Annotated[
        bool,
        typer.Option(
            help="Run as one of several JAX processes (hosts) that share the members: on SLURM "
            "or Open MPI with no other option, else with --coordinator, --num-processes and "
            "--process-id. Start the same command once per process, --out on a filesystem "
            "they share."
        ),
    ] = False,
    coordinator: Annotated[
        str | None,
        typer.Option(help="HOST:PORT where process 0 listens for the others (with --distributed)."),
    ] = None,
    num_processes: Annotated[
        int | None, typer.Option(help="How many processes (with --coordinator).")
    ] = None,
    process_id: Annotated[
        int | None, typer.Option(help="This process's number, 0 to N-1 (with --coordinator).")
    ] = None,
) -> None:
    """Train a named grid of members, one vmapped program per static shape.

    Example (five seeds of a configuration, on your own task):

        vf sweep STORE --sweep seeds --out runs/seeds --config paper-live --task-file task.toml

    On two hosts (the members sharded over every device of both; docs/training.md):

        vf sweep STORE --sweep seeds --out /shared/seeds --distributed \
            --coordinator host0:4321 --num-processes 2 --process-id 0   # and 1 on host1
    """
    spec = _named_sweep(sweep_name, sweep_file)  # before the JAX core loads
    matmul_env()
    _quiet_orbax()
    logs = _logs(tensorboard, wandb)
    explicit = (coordinator, num_processes, process_id)
    check(
        all(x is None for x in explicit) or (distributed and None not in explicit),
        "--coordinator, --num-processes and --process-id go together, with --distributed",
    )
    if num_processes is not None:
        check(num_processes >= 1, f"--num-processes must be >= 1, got {num_processes}")
        check(
            0 <= process_id < num_processes,
            f"--process-id must be within 0..{num_processes - 1}, got {process_id}",
        )
    if distributed:  # before any JAX computation
        from vfjax.run import init_distributed

        init_distributed(coordinator, num_processes, process_id)
    check(
        not (out.exists() and any(out.iterdir())) or resume or force,
        f"{out} exists; pass --resume to continue it or --force to start over",
    )
    fs, cfg, stages, anns = _store_inputs(store, config or spec.base, set_, task_file, annotations)
    from vfjax.data import load_corpus
    from vfjax.rundir import run_assets
    from vfjax.sweep import run_sweep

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
        val_episodes=val_episode or (),
        assets=run_assets(fs, stages, store, annotations),
        logs=logs,
    )
    from vfjax.run import is_primary

    if is_primary():
        typer.echo(f"{len(rows)} members; results in {out / 'results.md'}")
        _where_logs(out, logs, "*/chunk-*")
