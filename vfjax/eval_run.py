"""`vf eval`: a run (or every run of a sweep) evaluated to files.

RUN/eval/ gets metrics.json (`vfjax.evaluate.Metrics`), predictions.parquet
(`vfjax.formats.predictions`) and report.md with its figures (`vfjax.report`); a run whose
members differ in more than their seed gets one such directory per member. SWEEP/eval/ gets the
sweep's table of members and its scatter.

The layers, each importing only those before it: `vfjax.predict` (the model over a store) ->
`vfjax.evaluate` (the metrics) -> `vfjax.report` (figures, markdown) -> this module.
"""

from __future__ import annotations

import csv
import dataclasses
from pathlib import Path
from typing import Any

from vfjax.evaluate import METRICS_FILE, EvaluatedRun, Metrics, SweepRow, evaluate
from vfjax.formats import atomic
from vfjax.formats.errors import reason
from vfjax.formats.predictions import PREDICTIONS_FILE
from vfjax.predict import members_subset, pred_member, predict
from vfjax.report import (
    Extras,
    member_title,
    write_members_index,
    write_report,
    write_sweep_report,
)
from vfjax.rundir import RunDirError, RunInfo, load_run

SWEEP_MARKER = "sweep.json"  # what `vf sweep` writes in a sweep directory


def run_inputs(run: RunInfo, store_url=None, annotation_dirs=None, task_file=None):
    """(store, stages, annotations) of a run: its own store and task unless given others."""
    from vfjax.data import store_annotations
    from vfjax.formats.stages import load_task
    from vfjax.formats.store import open_store

    url = store_url or run.store_url
    if url is None:
        raise RunDirError(f"{run.run_dir}: assets.json names no feature store; pass --store")
    fs = open_store(url)
    for key, want in (("n_views", run.cfg.model.n_views), ("view_dim", run.cfg.model.view_dim)):
        if getattr(fs, key) != want:
            raise RunDirError(f"{url}: {key} is {getattr(fs, key)}, the run was trained on {want}")
    stages = load_task(task_file) if task_file else run.stages()
    dirs = annotation_dirs or run.assets.get("annotations")
    anns, _ = store_annotations(fs, stages, dirs)
    return fs, stages, anns


def same_store(a: str | None, b: str | None) -> bool:
    """Whether two store URLs (paths or file:// URLs) name the same store."""
    if a is None or b is None:
        return a == b

    def norm(u: str) -> str:
        u = str(u).removeprefix("file://")
        return str(Path(u).resolve()) if "://" not in u else u.rstrip("/")

    return norm(a) == norm(b)


def write_metrics(path: Path, metrics: Metrics) -> Path:
    """metrics.json (indent 2, a trailing newline), atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic.write_json(path, metrics.to_dict())


def varied_hparams(members: list[dict[str, Any]]) -> set[str]:
    """The hyperparameters that differ between a run's members (assets.json "members")."""
    if len(members) < 2:
        return set()
    return {k for k in members[0] if any(m.get(k) != members[0][k] for m in members[1:])}


def evaluate_run(
    run_dir: Path,
    *,
    store_url: str | None = None,
    annotation_dirs=None,
    task_file=None,
    out: Path | None = None,
    fpr: float = 0.05,
    sustain: int = 2,
    window_s: float = 10.0,
    n_boot: int = 1000,
    at_init: bool = False,
) -> tuple[Metrics, Path]:
    """`vf eval` on one run: `out` (default RUN/eval) gets metrics.json, predictions.parquet,
    report.md and its PNGs. Returns (metrics, report path).

    `at_init`: also score the members at initialisation (epoch 0) and put them beside the
    trained ones in the report (its figures and a table)."""
    run = load_run(run_dir)
    fs, stages, anns = run_inputs(run, store_url, annotation_dirs, task_file)
    other = store_url is not None and not same_store(store_url, run.store_url)
    pred = predict(run, fs, anns, stages.n_stages, other_store=other)
    extras = Extras(gamma=run.cfg.labels.gamma, mc_learnt=run.cfg.train.mc_weight > 0.0)
    if at_init:
        init = predict(
            run, fs, anns, stages.n_stages, other_store=other, params=initial_params(run)
        )
        init_metrics = evaluate(init, fpr=fpr, sustain=sustain, window_s=window_s, n_boot=0)
        extras = dataclasses.replace(extras, at_init=init, at_init_metrics=init_metrics)
    hparams = run.members
    split_source = (
        "every labelled episode of a store the run was not trained on" if other
        else "the run's own validation episodes, never trained on"
    )  # fmt: skip
    metrics = dataclasses.replace(
        evaluate(pred, fpr=fpr, sustain=sustain, window_s=window_s, n_boot=n_boot),
        source=EvaluatedRun(
            split_source=split_source,
            run=str(run.run_dir),
            store=str(store_url or run.store_url),
            config=run.cfg.name,
        ),
        members_hparams=hparams,
    )
    out = Path(out) if out is not None else run.run_dir / "eval"
    out.mkdir(parents=True, exist_ok=True)
    pred.write(out / PREDICTIONS_FILE)
    write_metrics(out / METRICS_FILE, metrics)
    varied = sorted(varied_hparams(hparams))
    if set(varied) - {"seed"}:
        # Members that differ in more than their seed (a label-shape sweep, a grid): their mean
        # is no ensemble anyone would deploy, so each member gets its own report.
        reports = []
        for m in range(pred.member_v_mc.shape[0]):
            sub = out / f"member-{m}"
            mm = evaluate(members_subset(pred, [m]), fpr=fpr, sustain=sustain,
                          window_s=window_s, n_boot=n_boot)  # fmt: skip
            mm = dataclasses.replace(mm, members_hparams=[hparams[m]])
            write_metrics(sub / METRICS_FILE, mm)
            title = member_title(m, hparams[m], varied)
            sub_extras = extras
            if extras.at_init is not None:
                one = pred_member(extras.at_init, m)
                sub_extras = dataclasses.replace(
                    extras, at_init=one, at_init_metrics=evaluate(
                        one, fpr=fpr, sustain=sustain, window_s=window_s, n_boot=0
                    ),
                )  # fmt: skip
            reports.append(write_report(sub, pred_member(pred, m), mm, run_dir=run.run_dir,
                                        title=title, extras=sub_extras))  # fmt: skip
        return metrics, write_members_index(out, metrics, varied, reports)
    return metrics, write_report(out, pred, metrics, run_dir=run.run_dir, extras=extras)


def initial_params(run: RunInfo):
    """The stacked parameters every member of `run` started from (epoch 0): drawn from each
    member's seed exactly as the training program's `init` draws them."""
    import jax

    from vfjax.model import init_params, seed_keys

    seeds = [int(m.get("seed", run.cfg.train.seed)) for m in run.members]
    params = [init_params(run.cfg.model, seed_keys(s)[0]) for s in seeds]
    return jax.tree.map(lambda *xs: jax.numpy.stack(xs), *params)


def is_sweep(path: Path) -> bool:
    return (Path(path) / SWEEP_MARKER).is_file()


def evaluate_sweep(sweep_dir: Path, *, n_boot: int = 200, **kwargs) -> tuple[list[SweepRow], Path]:
    """`vf eval` on a sweep directory: every run evaluated (its own eval/), then one table of
    members and the sweep scatter in SWEEP/eval/. Returns (rows, report path)."""
    sweep_dir = Path(sweep_dir).absolute()
    runs = sorted(p.parent for p in sweep_dir.glob("*/chunk-*/config.json"))
    if not runs:
        raise ValueError(f"{sweep_dir}: a sweep directory with no runs in it")
    path = sweep_dir / "results.csv"
    try:
        with path.open() as f:
            results = {
                (r["group"], Path(r["run"]).name, int(r["slot"])): r for r in csv.DictReader(f)
            }
    except FileNotFoundError:
        raise ValueError(f"{path}: missing; has the sweep finished its first epoch?") from None
    except (KeyError, ValueError) as e:
        raise ValueError(f"{path}: not a vf sweep results table ({reason(e)})") from None
    rows = []
    for run_dir in runs:
        metrics, _ = evaluate_run(run_dir, n_boot=n_boot, **kwargs)
        group = run_dir.parent.name
        hparams = metrics.members_hparams or []
        for m in metrics.members:
            hp = hparams[m.member] if hparams else {}
            res = results.get((group, run_dir.name, m.member), {})
            rows.append(SweepRow(
                group=group, run=str(run_dir), slot=m.member, member=res.get("member", m.member),
                shape=res.get("shape", ""), seed=hp.get("seed"),
                best_epoch=res.get("best_epoch"),
                val_mse_own_target=float(res["best_val_mse"]) if res else None,
                mse=m.mse, mae=m.mae, delta_v=m.delta_v, mean_v_success=m.mean_v_success,
                mean_v_fail=m.mean_v_fail, rollout_mae=m.rollout_mae, auroc=m.auroc,
                average_precision=m.average_precision, ensemble_of_run=False,
            ))  # fmt: skip
        if metrics.n_members > 1 and not varied_hparams(hparams) - {"seed"}:
            v, d = metrics.value, metrics.detection  # an ensemble of seeds, nothing else varied
            rows.append(SweepRow(
                group=group, run=str(run_dir), slot="ensemble", member="ensemble", shape="",
                seed="all", best_epoch="", val_mse_own_target="",
                mse=v.mse, mae=v.mae, delta_v=v.delta_v, mean_v_success=v.mean_v_success,
                mean_v_fail=v.mean_v_fail, rollout_mae=v.rollout_mae,
                auroc=d.auroc, average_precision=d.average_precision, ensemble_of_run=True,
            ))  # fmt: skip
    report = write_sweep_report(sweep_dir / "eval", sweep_dir, rows)
    return rows, report
