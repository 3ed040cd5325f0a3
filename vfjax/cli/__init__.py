"""The `vf` command: one subcommand per step of the job (`vf --help` lists them)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    help="vfjax: ValueFormer, a causal transformer value function for robot rollouts.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
labels_app = typer.Typer(help="The per-frame labels: inspect and plot the label shapes.")
config_app = typer.Typer(help="The registry of named configurations.")
annotations_app = typer.Typer(help="Annotation tables beside a dataset: validate them.")
app.add_typer(labels_app, name="labels", no_args_is_help=True)
app.add_typer(config_app, name="config", no_args_is_help=True)
app.add_typer(annotations_app, name="annotations", no_args_is_help=True)


def _fail(message: str) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=2)


# ---------------------------------------------------------------------------------- labels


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
        typer.Option(
            help="Failure shape: mc-smooth, outcome-scaled, cliff, c-linear, c-late or flat-zero."
        ),
    ] = "mc-smooth",
    gamma: Annotated[float, typer.Option(help="Horizon discount per sample.")] = 0.99,
    rho: Annotated[float, typer.Option(help="C-late's late fraction of the window.")] = 0.25,
) -> None:
    """Print the per-frame V_mc of one synthetic episode as CSV (header `k,v_mc`)."""
    import numpy as np

    from vfjax import labels as L

    if frames < 1:
        _fail(f"--frames must be >= 1, got {frames}")
    if n_stages < 1:
        _fail(f"--n-stages must be >= 1, got {n_stages}")
    if stages_done is not None and not 0 <= stages_done <= n_stages:
        _fail(f"--stages-done must be in [0, {n_stages}], got {stages_done}")
    if not 0.0 < gamma < 1.0:
        _fail(f"--gamma must be in (0, 1), got {gamma}")
    try:
        params = L.LabelParams.create(shape=shape, gamma=gamma, rho=rho)
    except ValueError as e:
        _fail(str(e))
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
    """Draw the paper's label figures: gamma panel, success, the five failure shapes."""
    from vfjax.plots import plot_label_shapes

    if out.exists() and not force:
        _fail(f"{out} exists; pass --force to overwrite it")
    if n_stages < 4 or frames < 2:
        _fail(
            "the figure draws failures at stages 1, 2 and 4: needs --n-stages >= 4, --frames >= 2"
        )
    plot_label_shapes(out, frames=frames, n_stages=n_stages, gamma=gamma)
    typer.echo(f"wrote {out}")


# ---------------------------------------------------------------------------------- config


@config_app.command("list")
def config_list() -> None:
    """List the named configurations with a one-line description each."""
    from vfjax.config import CONFIGS

    for name, cfg in CONFIGS.items():
        typer.echo(f"{name:22s} {cfg.description}")


@config_app.command("show")
def config_show(
    name: Annotated[str, typer.Argument(help="A name from `vf config list`.")],
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Override a field: section.field=value (repeatable)."),
    ] = None,
) -> None:
    """Print a configuration as JSON, after any --set overrides (validated)."""
    from vfjax.config import get_config, override

    try:
        cfg = override(get_config(name), set_ or [])
    except ValueError as e:
        _fail(str(e))
    typer.echo(cfg.to_json())


# ----------------------------------------------------------------------------- annotations


def _task(task: str, task_file: Path | None):
    from vfjax.formats.stages import get_task, load_task

    return load_task(task_file) if task_file is not None else get_task(task)


@annotations_app.command("check")
def annotations_check(
    dataset: Annotated[Path, typer.Argument(help="A local LeRobot dataset (v2.0, v2.1 or v3.0).")],
    annotations: Annotated[
        Path | None,
        typer.Option(
            help="Directory of failures.csv, intervals.csv, severity.csv "
            "(default: DATASET/annotations)."
        ),
    ] = None,
    task: Annotated[
        str,
        typer.Option(
            help="Stage vocabulary for free-text reasons (sandwich, transfer-cube, insertion)."
        ),
    ] = "sandwich",
    task_file: Annotated[
        Path | None, typer.Option(help="A task of your own as TOML (overrides --task).")
    ] = None,
    source: Annotated[
        str | None,
        typer.Option(
            help="Source tag of the dataset (expert, rollout, hil); unannotated "
            "episodes of an expert dataset count as successes."
        ),
    ] = None,
) -> None:
    """Validate the annotation tables against the dataset and summarise them."""
    import dataclasses
    from collections import Counter

    from vfjax.formats.annotations import AnnotationError, read_annotations
    from vfjax.formats.lerobot import read_lerobot_episodes

    directory = annotations if annotations is not None else dataset / "annotations"
    if not directory.is_dir():
        _fail(f"{directory}: no annotation directory")
    try:
        stages = _task(task, task_file)
        episodes = read_lerobot_episodes(dataset)
        if source is not None:
            if source not in ("expert", "rollout", "hil"):
                raise ValueError(f"--source must be expert, rollout or hil, not {source!r}")
            episodes = {k: dataclasses.replace(v, source=source) for k, v in episodes.items()}
        result = read_annotations(directory, episodes, stages)
    except AnnotationError as e:
        _fail(f"{len(e.problems)} problem(s) in {directory}:\n{e}")
    except ValueError as e:
        _fail(str(e))
    anns = result.episodes.values()
    failures = [a for a in anns if a.outcome == "failure"]
    recovered = [a for a in anns if a.outcome == "success" and a.intervals]
    done = Counter(a.stages_done for a in failures)
    typer.echo(
        f"{dataset}: {len(episodes)} episodes; task {stages.name!r} ({stages.n_stages} stages)"
    )
    typer.echo(
        f"  outcome known: {len(result.episodes)} ({len(anns) - len(failures)} success, "
        f"{len(failures)} failure)"
    )
    typer.echo(
        "  failures by stages done: "
        + (
            ", ".join(
                f"{k if k is not None else 'unannotated'}: {v}"
                for k, v in sorted(done.items(), key=str)
            )
            or "none"
        )
    )
    typer.echo(
        f"  mistake intervals: {sum(len(a.intervals) for a in anns)} "
        f"({len(recovered)} successful episodes with a recovered mistake)"
    )
    if result.unknown:
        shown = ", ".join(map(str, result.unknown[:20])) + (
            " ..." if len(result.unknown) > 20 else ""
        )
        typer.echo(f"  outcome unknown, left out: {len(result.unknown)} episode(s): {shown}")


# ----------------------------------------------------------------------------------- train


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
    stages = _task(cfg.data.task, task_file)
    anns, _ = store_annotations(fs, stages, annotations)
    return fs, cfg, stages, anns


@app.command("train")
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
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Override a field: section.field=value (repeatable)."),
    ] = None,
    annotations: Annotated[
        list[Path] | None,
        typer.Option(
            help="Annotation directory of each source dataset, in the store's order "
            "(default: each dataset's annotations/ folder)."
        ),
    ] = None,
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
    from vfjax.data import build_train_data, describe, load_corpus, n_train_rows
    from vfjax.formats.annotations import AnnotationError
    from vfjax.formats.store import StoreError
    from vfjax.run import RunExistsError, fit
    from vfjax.train import HParams, stack_members

    try:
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
            n_train_rows(data),
            stack_members([HParams.from_config(cfg)]),
            out,
            resume=resume,
            force=force,
            assets={
                "store": {"url": str(store), "meta": fs.meta},
                "encoder": fs.provenance(),
                "task": stages.name,
                "annotations": [str(a) for a in annotations] if annotations else None,
            },
        )
    except AnnotationError as e:
        _fail(f"{len(e.problems)} annotation problem(s):\n{e}")
    except (StoreError, RunExistsError, ValueError) as e:
        _fail(str(e))
    typer.echo(
        f"best val MSE {result.best_val_mse[0]:.5f} at epoch {result.best_epoch[0]} of "
        f"{result.epochs_run}; run in {result.run_dir}"
    )


def _named_sweep(name: str, sweep_file: Path | None):
    """A sweep from the package's registry (`vfjax.sweeps.SWEEPS`), or from a Python file of
    the user's that defines a SWEEPS dict."""
    import difflib
    import importlib.util

    if sweep_file is None:
        from vfjax.sweeps import SWEEPS as sweeps

        where = "vfjax.sweeps"
    else:
        if not sweep_file.is_file():
            raise ValueError(f"{sweep_file}: no sweep file")
        spec = importlib.util.spec_from_file_location("vf_user_sweeps", sweep_file)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        sweeps, where = module.SWEEPS, str(sweep_file)
    if name not in sweeps:
        close = difflib.get_close_matches(name, sweeps, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"unknown sweep {name!r} in {where} (known: {', '.join(sweeps)}){hint}")
    return sweeps[name]


@app.command("sweep")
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
    set_: Annotated[
        list[str] | None, typer.Option("--set", help="Override a field of the base config.")
    ] = None,
    sweep_file: Annotated[
        Path | None, typer.Option(help="Python file with a SWEEPS dict of vfjax.sweep.Sweep.")
    ] = None,
    chunk: Annotated[int, typer.Option(help="At most this many members per program.")] = 16,
    annotations: Annotated[
        list[Path] | None,
        typer.Option(help="Annotation directory of each source dataset, in the store's order."),
    ] = None,
    resume: Annotated[bool, typer.Option(help="Continue an interrupted sweep.")] = False,
    force: Annotated[bool, typer.Option(help="Delete an existing sweep in --out first.")] = False,
) -> None:
    """Train a named grid of members, one vmapped program per static shape."""
    from vfjax.data import load_corpus
    from vfjax.formats.annotations import AnnotationError
    from vfjax.formats.store import StoreError
    from vfjax.run import RunExistsError
    from vfjax.sweep import run_sweep

    try:
        spec = _named_sweep(sweep_name, sweep_file)
        fs, cfg, stages, anns = _store_inputs(store, config or spec.base, set_, None, annotations)
        if out.exists() and any(out.iterdir()) and not (resume or force):
            raise RunExistsError(
                f"{out} exists; pass --resume to continue it or --force to start over"
            )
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
            assets={
                "store": {"url": str(store), "meta": fs.meta},
                "encoder": fs.provenance(),
                "task": stages.name,
                "annotations": [str(a) for a in annotations] if annotations else None,
            },
        )
    except AnnotationError as e:
        _fail(f"{len(e.problems)} annotation problem(s):\n{e}")
    except (StoreError, RunExistsError, ValueError) as e:
        _fail(str(e))
    typer.echo(f"{len(rows)} members; results in {out / 'results.md'}")


# ------------------------------------------------------------------------------------ eval


@app.command("eval")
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
            "most 200 per run)."
        ),
    ] = 1000,
) -> None:
    """Evaluate a run: metrics.json, predictions.parquet and report.md with its figures."""
    from vfjax.evaluate import evaluate_run, evaluate_sweep, is_sweep
    from vfjax.formats.annotations import AnnotationError
    from vfjax.formats.store import StoreError

    if not 0.0 < fpr < 1.0:
        _fail(f"--fpr must be in (0, 1), got {fpr}")
    if sustain < 1:
        _fail(f"--sustain must be >= 1, got {sustain}")
    if not window > 0:
        _fail(f"--window must be > 0 seconds, got {window}")
    if n_boot < 0:
        _fail(f"--n-boot must be >= 0, got {n_boot}")
    kwargs = dict(
        store_url=store, annotation_dirs=annotations, task_file=task_file, fpr=fpr,
        sustain=sustain, window_s=window,
    )  # fmt: skip
    try:
        if is_sweep(run):
            if out is not None:
                raise ValueError("--out is for a single run; a sweep writes SWEEP/eval/")
            rows, report = evaluate_sweep(run, n_boot=min(n_boot, 200), **kwargs)
            typer.echo(f"{len(rows)} rows; report in {report}")
            return
        m, report = evaluate_run(run, out=out, n_boot=n_boot, **kwargs)
    except AnnotationError as e:
        _fail(f"{len(e.problems)} annotation problem(s):\n{e}")
    except (StoreError, ValueError, FileNotFoundError) as e:
        _fail(str(e))
    v, d = m["value"], m["detection"]
    if m["random_init_encoder"]:
        typer.secho("note: the encoder was random-initialised (see the report)", fg="yellow")

    def f(x, spec=".4g"):
        return "n/a" if x is None else format(x, spec)

    typer.echo(
        f"val MSE {f(v['mse'])}  MAE {f(v['mae'])}  Delta V {f(v['delta_v'], '.3f')}  "
        f"AUROC {f(d['auroc'], '.3f')}  AP {f(d['average_precision'], '.3f')}  "
        f"alert threshold {f(d['threshold'], '.3f')}"
    )
    typer.echo(f"report: {report}")


# ------------------------------------------------------------------------------------ demo


@app.command("demo")
def demo(
    out: Annotated[Path, typer.Option(help="Directory for every artefact of the job.")] = Path(
        "demo"
    ),
    episodes: Annotated[int, typer.Option(help="Simulated episodes to make.")] = 32,
    epochs: Annotated[int, typer.Option(help="Training epochs (at most; early stopping).")] = 40,
    weights: Annotated[
        Path | None,
        typer.Option(
            help="Real DINOv3 weights (Hugging Face folder or Meta's .pth); default: "
            "$VF_DINOV3_WEIGHTS, else a random-initialised encoder (the demo says so)."
        ),
    ] = None,
    dinov3_size: Annotated[
        str, typer.Option(help="DINOv3 size: vit-s16, vit-b16 or vit-l16.")
    ] = "vit-s16",
    resolution: Annotated[
        int | None,
        typer.Option(
            help="Encoder input size in px (default: 32 for the random encoder, whose features "
            "mean nothing at any size; 224 with real weights)."
        ),
    ] = None,
    force: Annotated[bool, typer.Option(help="Delete --out first and start over.")] = False,
) -> None:
    """The whole job on data the project makes itself: simulate, extract, train, evaluate,
    weight, export, serve and replay; ends with DIR/report.md."""
    from vfjax.cli.demo import Demo, DemoError, DemoSize, run_demo, weights_from_env

    if epochs < 2:
        _fail(f"--epochs must be >= 2 (one of warm-up), got {epochs}")
    if episodes < 8:
        _fail(f"--episodes must be >= 8 (train and validation need several), got {episodes}")
    w = weights_from_env(weights)
    if w is not None and not w.exists():
        _fail(f"DINOv3 weights {w} do not exist")
    if w is None:
        typer.secho(
            "note: no DINOv3 weights given (--weights or $VF_DINOV3_WEIGHTS): using a "
            "random-initialised encoder; the report says so.",
            fg="yellow",
        )
    if resolution is None:
        resolution = 32 if w is None else 224
    size = DemoSize(episodes=episodes, epochs=epochs, resolution=resolution)
    try:
        report = run_demo(Demo(out, size, weights=w, dinov3_size=dinov3_size), force=force)
    except DemoError as e:
        _fail(str(e))
    import json

    summary = json.loads((report.parent / "summary.json").read_text())
    v, d = summary["value"], summary["detection"]

    def f(x, spec=".3f"):
        return "n/a" if x is None else format(x, spec)

    typer.echo("")
    typer.echo(f"encoder: {summary['encoder']}")
    typer.echo(f"V_mc: val MSE {f(v['mse'], '.4g')}, MAE {f(v['mae'])}, Delta V {f(v['delta_v'])}")
    typer.echo(
        f"p_fail: AUROC {f(d['auroc'])}, AP {f(d['average_precision'])}, alert threshold "
        f"{f(d['threshold'])} (matched {d['fpr_target']:.0%} FPR)"
    )
    typer.echo(f"signatures found: {', '.join(summary['signatures']) or 'none'}")
    for scheme, s in summary["weights"].items():
        if s:
            typer.echo(
                f"weights {scheme}: p_eff {f(s.get('p_eff'))}, masked share "
                f"{f(s.get('masked_share'))}, median autonomous weight "
                f"{f((s.get('autonomous_weight') or {}).get('median'))}"
            )
    typer.echo(f"the steps took {summary['total_s'] / 60:.1f} min; report: {report}")


# ------------------------------------------------------------------- commands kept in modules
# Steps that need torch, lerobot or MuJoCo live in features/. Each such module defines
# `register(app)`, adding its commands with typer signatures only; torch is imported inside the
# command when it runs, so `vf --help` and the JAX-side commands work without the torch extra.
# Larger JAX-side steps register the same way, to keep this file about the core commands.
FEATURE_COMMANDS = (
    "vfjax.cli.weights",
    "vfjax.cli.extract",
    "vfjax.cli.sim",
    "vfjax.cli.serve",
)


def _register_feature_commands() -> None:
    import importlib
    import importlib.util

    for name in FEATURE_COMMANDS:
        if importlib.util.find_spec(name) is not None:
            importlib.import_module(name).register(app)


_register_feature_commands()


def main() -> None:
    app()


if __name__ == "__main__":
    main()
