"""`vf eval`: metrics, predictions and the report of a run, or of every run of a sweep."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vfjax.cli.errors import ArgumentError, check

# Bootstrap resamples per run of a sweep at most (vfjax.eval_run.evaluate_sweep's default).
SWEEP_MAX_BOOT = 200


def eval_(
    run: Annotated[
        Path, typer.Argument(help="Run directory of `vf train`, or a sweep of `vf sweep`.")
    ],
    store: Annotated[
        str | None,
        typer.Option(help="Feature store to evaluate on (default: the one the run trained on)."),
    ] = None,
    annotations: Annotated[
        list[Path] | None,
        typer.Option(help="Annotation directory of each source dataset (default: the run's)."),
    ] = None,
    task_file: Annotated[
        Path | None, typer.Option(help="Stage vocabulary as TOML (default: the run's task).")
    ] = None,
    out: Annotated[Path | None, typer.Option(help="Output directory (default: RUN/eval).")] = None,
    fpr: Annotated[
        float, typer.Option(help="Per-frame false-positive rate of the alert threshold.")
    ] = 0.05,
    sustain: Annotated[
        int, typer.Option(help="Samples in a row above the threshold that make an alert.")
    ] = 2,
    window: Annotated[
        float, typer.Option(help="Seconds either side of an onset in which an alert counts.")
    ] = 10.0,
    n_boot: Annotated[
        int,
        typer.Option(
            help="Bootstrap resamples over episodes for the intervals (0: none; a sweep uses at "
            f"most {SWEEP_MAX_BOOT} per run)."
        ),
    ] = 1000,
) -> None:
    """Evaluate a run: metrics.json, predictions.parquet and report.md with its figures.

    The run names its store, annotations and task; --store, --annotations and --task-file
    evaluate it on others. Example:

        vf eval runs/main --fpr 0.05
    """
    check(0.0 < fpr < 1.0, f"--fpr must be in (0, 1), got {fpr}")
    check(sustain >= 1, f"--sustain must be >= 1, got {sustain}")
    check(window > 0, f"--window must be > 0 seconds, got {window}")
    check(n_boot >= 0, f"--n-boot must be >= 0, got {n_boot}")
    from vfjax.eval_run import evaluate_run, evaluate_sweep, is_sweep

    kwargs = dict(
        store_url=store, annotation_dirs=annotations, task_file=task_file, fpr=fpr,
        sustain=sustain, window_s=window,
    )  # fmt: skip
    if is_sweep(run):
        if out is not None:
            raise ArgumentError("--out is for a single run; a sweep writes SWEEP/eval/")
        rows, report = evaluate_sweep(run, n_boot=min(n_boot, SWEEP_MAX_BOOT), **kwargs)
        typer.echo(f"{len(rows)} rows; report in {report}")
        return
    m, report = evaluate_run(run, out=out, n_boot=n_boot, **kwargs)
    print_run_metrics(m, report)


def print_run_metrics(m, report: Path) -> None:
    """`vf eval`'s summary of one run (`m`: vfjax.evaluate.Metrics): the headline figures and
    where the report is."""
    v, d = m.value, m.detection
    if m.random_init_encoder:
        typer.secho("note: the encoder was random-initialised (see the report)", fg="yellow")

    def f(x, spec=".4g"):
        return "n/a" if x is None else format(x, spec)

    typer.echo(
        f"val MSE {f(v.mse)}  MAE {f(v.mae)}  Delta V {f(v.delta_v, '.3f')}  "
        f"AUROC {f(d.auroc, '.3f')}  AP {f(d.average_precision, '.3f')}  "
        f"alert threshold {f(d.threshold, '.3f')}"
    )
    typer.echo(f"report: {report}")
