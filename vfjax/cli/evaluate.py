"""`vf eval`: metrics, predictions and the report of a run, or of every run of a sweep; with
`--rrd`, rerun recordings of its episodes (features.rerun_rec, docs/evaluation.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from vfjax.cli.errors import ArgumentError, check

# Bootstrap resamples per run of a sweep at most (vfjax.eval_run.evaluate_sweep's default).
SWEEP_MAX_BOOT = 200
# What `--rrd` reads of the predictions just written.
RRD_COLUMNS = ("episode", "dataset", "episode_index", "frame_index", "timestamp", "split",
               "takeover", "v_mc", "p_fail", "label_bin", "mask_bin")  # fmt: skip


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
    rrd: Annotated[
        Path | None,
        typer.Option(
            help="Also write each evaluated episode as a rerun recording, DIR/episode_NNNNNN.rrd: "
            "the cameras, V_mc, p_fail, the alert threshold, alerts, mistakes and takeovers; "
            "open one with `rerun FILE`."
        ),
    ] = None,
    rrd_every: Annotated[
        int,
        typer.Option(
            help="With --rrd: camera frames at every Nth sample of the store (1: every sample "
            "the critic scored); the series keep every sample."
        ),
    ] = 1,
    at_init: Annotated[
        bool,
        typer.Option(
            help="Also score the members at initialisation (epoch 0, from their seeds) and put "
            "them beside the trained ones in the report (one more pass over the store)."
        ),
    ] = False,
) -> None:
    """Evaluate a run: metrics.json, predictions.parquet and report.md with its figures.

    The run names its store, annotations and task; --store, --annotations and --task-file
    evaluate it on others. --rrd writes rerun recordings of the evaluated episodes, with the
    frames of the datasets the store was extracted from where they are reachable. Example:

        vf eval runs/main --fpr 0.05 --rrd runs/main/eval/rrd
    """
    check(0.0 < fpr < 1.0, f"--fpr must be in (0, 1), got {fpr}")
    check(sustain >= 1, f"--sustain must be >= 1, got {sustain}")
    check(window > 0, f"--window must be > 0 seconds, got {window}")
    check(n_boot >= 0, f"--n-boot must be >= 0, got {n_boot}")
    check(rrd_every >= 1, f"--rrd-every must be >= 1, got {rrd_every}")
    check(rrd is None or not rrd.is_file(), f"--rrd {rrd} is a file; --rrd names a directory")
    from vfjax.eval_run import evaluate_run, evaluate_sweep, is_sweep

    if rrd is not None:
        check(not is_sweep(run), "--rrd is for a single run; evaluate each run of the sweep")
        try:  # before the evaluation, not after it
            import features.rerun_rec  # noqa: F401
        except ModuleNotFoundError as e:
            raise ArgumentError(
                f"--rrd needs {e.name}, which comes with the torch extra: "
                "pip install 'vfjax[jax,torch]'"
            ) from None

    kwargs = dict(
        store_url=store, annotation_dirs=annotations, task_file=task_file, fpr=fpr,
        sustain=sustain, window_s=window, at_init=at_init,
    )  # fmt: skip
    if is_sweep(run):
        if out is not None:
            raise ArgumentError("--out is for a single run; a sweep writes SWEEP/eval/")
        rows, report = evaluate_sweep(run, n_boot=min(n_boot, SWEEP_MAX_BOOT), **kwargs)
        typer.echo(f"{len(rows)} rows; report in {report}")
        return
    m, report = evaluate_run(run, out=out, n_boot=n_boot, **kwargs)
    print_run_metrics(m, report)
    if rrd is not None:
        written = write_recordings(report.parent, rrd, m, every=rrd_every)
        example = f" (open one with `rerun {written[0]}`)" if written else ""
        typer.echo(f"rerun: {len(written)} recording(s) in {rrd}{example}")


def write_recordings(eval_dir: Path, rrd_dir: Path, m, *, every: int = 1) -> list[Path]:
    """`vf eval --rrd`: each evaluated episode of `eval_dir`'s predictions as a rerun recording
    (`features.rerun_rec`), with the alert rule of `m` (vfjax.evaluate.Metrics) and the frames of
    the store's source datasets; a dataset that cannot be read here is named and its episodes'
    recordings have no camera streams. Returns the files written."""
    import numpy as np

    from features.rerun_rec import EpisodeTrack, episode_frames, write_recording
    from vfjax.formats.lerobot import DatasetError, FrameTables, open_dataset
    from vfjax.formats.predictions import PREDICTIONS_FILE, read_predictions
    from vfjax.formats.store import open_store
    from vfjax.metrics import sustained_alerts

    def note(text: str) -> None:
        typer.secho(f"note: {text}", fg="yellow", err=True)

    cols = read_predictions(eval_dir / PREDICTIONS_FILE, RRD_COLUMNS)
    fs = open_store(m.source.store)
    sources = fs.meta["sources"]
    cameras = list(dict.fromkeys(v["camera"] for v in fs.meta["views"]))
    det = m.detection
    if det.threshold is None:
        note("the evaluation has no alert threshold (no good frame to set it on): the "
             "recordings have no threshold and no alerts")  # fmt: skip
    datasets: dict[int, tuple | None] = {}

    def dataset(d: int):
        if d not in datasets:
            try:
                ds = open_dataset(sources[d]["root"])
                datasets[d] = (ds, FrameTables(ds))
            except DatasetError as e:
                note(f"{e}; its episodes' recordings have no camera streams")
                datasets[d] = None
        return datasets[d]

    evaluated = cols["split"] == m.split
    written = []
    for episode in dict.fromkeys(cols["episode"][evaluated]):  # store order
        rows = np.flatnonzero(evaluated & (cols["episode"] == episode))
        d, index = int(cols["dataset"][rows[0]]), int(cols["episode_index"][rows[0]])
        p_fail = cols["p_fail"][rows]
        alert = None
        if det.threshold is not None:
            alert = sustained_alerts(p_fail >= det.threshold, det.sustain_samples)
        track = EpisodeTrack(
            frame_index=cols["frame_index"][rows], timestamp=cols["timestamp"][rows],
            v_mc=cols["v_mc"][rows], p_fail=p_fail, threshold=det.threshold, alert=alert,
            mistake=(cols["label_bin"][rows] < 0.5) & (cols["mask_bin"][rows] > 0),
            takeover=cols["takeover"][rows],
        )  # fmt: skip
        ticks = np.arange(0, len(rows), every)
        frames, opened = {}, dataset(d)
        if opened is not None:
            try:
                frames = episode_frames(
                    *opened, index, cameras, track.frame_index[ticks],
                    n_frames=int(fs.episodes["n_frames"][episode]),
                )  # fmt: skip
            except DatasetError as e:
                note(f"{e}; the recording of store episode {episode} has no camera streams")
        root = Path(sources[d]["root"])
        info = (
            f"**vf eval** of `{m.source.run}` on store `{m.source.store}` (store episode "
            f"{episode}), split {m.split}: episode {index} of `{root}`.\n\n"
            f"- encoder: {m.encoder}\n"
            f"- alert: p_fail >= {'none' if det.threshold is None else format(det.threshold, 'g')}"
            f" for {det.sustain_samples} sample(s) in a row "
            f"(matched per-frame FPR {det.fpr_target:g})\n"
            "- events/mistake: the frames whose V_bin target is 0 (the annotated mistakes, "
            "failures and takeovers the detection metrics score as positives)"
        )
        sub = rrd_dir / f"dataset-{d}" if len(sources) > 1 else rrd_dir
        written.append(write_recording(
            sub / f"episode_{index:06d}.rrd", track, name=f"{root.name}/episode_{index}",
            info=info, frames=frames, frame_ticks=ticks,
        ))  # fmt: skip
    return written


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
