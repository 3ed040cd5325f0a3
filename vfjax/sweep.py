"""Sweeps: a grid of members trained as one vmapped XLA program per static shape.

A `Sweep` is a list of `Group`s. A group fixes everything that decides shapes (its configuration
overrides: model size, `seq_len`, batch) and lists members that differ only in `HParams` (any of
`vfjax.train.FIELDS`: seed, learning rate, ..., and the label settings by their `LabelParams`
names; a shape by name or index). Each group trains with `vfjax.run.fit`, in chunks of at most
`chunk` members (to fit memory), with the member axis sharded over the available devices. Named
sweeps live in `vfjax/sweeps.py`. Each chunk's run directory has its members' TensorBoard runs
(`vfjax.curves`), so `tensorboard --logdir OUT` lists every member of the sweep.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
from tqdm import tqdm

from vfjax.config import SHAPE_NAMES, Config, override
from vfjax.curves import DEFAULT_LOGS, Logs
from vfjax.data import build_train_data
from vfjax.formats import atomic
from vfjax.run import fit, is_primary
from vfjax.sweeps import Sweep
from vfjax.train import FIELDS, HParams, stack_members


def member_hparams(cfg: Config, values: dict[str, Any]) -> HParams:
    """One member's HParams: the configuration's values with `values` replacing some."""
    unknown = set(values) - set(FIELDS)
    if unknown:
        raise ValueError(f"unknown sweep value(s) {sorted(unknown)} (known: {', '.join(FIELDS)})")
    return HParams.from_config(cfg, **values)


def _chunks(n: int, chunk: int, n_devices: int) -> list[range]:
    # Chunks divisible by the device count shard evenly; the last may be smaller.
    size = max(n_devices, (chunk // n_devices) * n_devices) if chunk >= n_devices else chunk
    return [range(i, min(i + size, n)) for i in range(0, n, size)]


def run_sweep(
    sweep: Sweep,
    base_cfg: Config,
    corpus,
    annotations,
    n_stages: int,
    out: Path,
    *,
    chunk: int = 16,
    resume: bool = False,
    force: bool = False,
    val_episodes=(),
    assets: dict[str, Any] | None = None,
    logs: Logs = DEFAULT_LOGS,
    log: Callable[[str], None] = print,
    side_by_side: bool = True,
) -> list[dict[str, Any]]:
    """Train every member of every group; returns (and writes) one results row per member.

    `logs`: where the curves go besides each run's history.csv (`vfjax.curves`; a W&B run per
    member, grouped by the sweep's name). `side_by_side`: with several devices (in one process)
    and several groups, the devices are split into disjoint sets and the groups' programs run at
    the same time, one set each (`device_sets`); else one after another over every device.
    """
    out = Path(out)
    rows: list[dict[str, Any]] = []
    n_devices = jax.device_count()  # every process's (`vfjax.run.init_distributed`)
    primary = is_primary()
    if not primary:  # process 0 prints and writes the results
        log = lambda *_: None  # noqa: E731
    sets = device_sets(len(sweep.groups)) if side_by_side else [None]
    size = n_devices if sets[0] is None else len(sets[0])
    plan = [(g, _chunks(len(g.members), chunk, size)) for g in sweep.groups]
    bar = tqdm(
        total=sum(len(c) for _, c in plan), desc=f"sweep {sweep.name}", unit="run",
        disable=None if primary else True, file=sys.stderr, dynamic_ncols=True,
    )  # fmt: skip

    def run_group(group, chunks, devices) -> list[dict[str, Any]]:
        rows: list[dict[str, Any]] = []
        cfg = override(base_cfg, list(group.overrides))
        data, split = build_train_data(
            corpus, annotations, cfg, n_stages, val_episodes=val_episodes
        )
        hps = [member_hparams(cfg, m) for m in group.members]
        for c, idx in enumerate(chunks):
            run_dir = out / group.name / f"chunk-{c}"
            with tqdm.external_write_mode():
                log(f"[{sweep.name}] group {group.name}: members {idx.start}..{idx.stop - 1}")
            named = dataclasses.replace(logs, name=f"{group.name}/chunk-{c}", group=sweep.name)
            result = fit(
                cfg, data, split, stack_members([hps[i] for i in idx]), run_dir,
                resume=resume and run_dir.exists(), force=force, assets=assets, logs=named,
                log=log, devices=devices,
            )  # fmt: skip
            bar.update()
            for j, i in enumerate(idx):
                last = {h["epoch"]: h for h in result.history if h["member"] == j}
                best = last.get(result.best_epoch[j], {})
                values = group.members[i]
                shape = values.get("shape", cfg.labels.shape)
                rows.append({
                    "group": group.name, "member": i, "run": str(run_dir), "slot": j,
                    "seed": int(values.get("seed", cfg.train.seed)),
                    "shape": shape if isinstance(shape, str) else SHAPE_NAMES[int(shape)],
                    **{k: v for k, v in values.items() if k not in ("seed", "shape")},
                    "overrides": " ".join(group.overrides),
                    "best_epoch": result.best_epoch[j], "epochs_run": result.epochs_run,
                    "best_val_mse": result.best_val_mse[j],
                    **{k: best.get(k) for k in ("val_mae", "val_loss_mc", "val_loss_bin")},
                    # a run that keeps checkpoints by another figure says which, and its best
                    **({"selected_on": result.select_on, "best_score": result.best_score[j]}
                       if result.select_on != "val_mse" else {}),
                })  # fmt: skip
        return rows

    if len(sets) == 1:
        for group, chunks in plan:
            rows += run_group(group, chunks, sets[0])
    else:  # each device set takes every len(sets)-th group, in order
        from concurrent.futures import ThreadPoolExecutor

        def run_set(k: int) -> list[list[dict[str, Any]]]:
            return [run_group(g, c, sets[k]) for g, c in plan[k :: len(sets)]]

        with ThreadPoolExecutor(len(sets), thread_name_prefix="group") as pool:
            done = list(pool.map(run_set, range(len(sets))))
        for i in range(len(plan)):  # the results in the sweep's order, not the finishing order
            rows += done[i % len(sets)][i // len(sets)]
    bar.close()
    if primary:
        _write_results(out, sweep, rows)
    return rows


def device_sets(n_groups: int) -> list:
    """Disjoint sets of this process's devices for groups to run side by side: as many sets as
    groups (at most one per device), of equal size; [None] (every device, one group after
    another) with one device, one group, or several processes (where every process must take
    part in every program)."""
    devices = jax.devices()
    k = min(n_groups, len(devices))
    if k < 2 or jax.process_count() > 1:
        return [None]
    size = len(devices) // k
    return [devices[i * size : (i + 1) * size] for i in range(k)]


def _write_results(out: Path, sweep: Sweep, rows: list[dict[str, Any]]) -> None:
    """sweep.json, results.md, then results.csv (which `vf eval SWEEP` requires), each
    atomically: a kill leaves each file old or new, never part of one."""
    columns = list(dict.fromkeys(k for r in rows for k in r))
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    shown = [c for c in columns if c not in ("run", "slot", "overrides")]
    fmt = lambda v: f"{v:.5g}" if isinstance(v, float) else str(v)  # noqa: E731
    lines = [f"# Sweep `{sweep.name}`", "", sweep.description, ""]
    lines += ["| " + " | ".join(shown) + " |", "|" + "---|" * len(shown)]
    lines += ["| " + " | ".join(fmt(r.get(c, "")) for c in shown) + " |" for r in rows]
    # The lowest of each figure the members kept their checkpoints by (groups may differ).
    lines.append("")
    for on in dict.fromkeys(r.get("selected_on", "val_mse") for r in rows):
        key, what = ("best_val_mse", "validation MSE") if on == "val_mse" else ("best_score", on)
        mine = [r for r in rows if r.get("selected_on", "val_mse") == on
                and math.isfinite(r[key])]  # fmt: skip
        if mine:
            best = min(mine, key=lambda r: r[key])
            lines.append(f"Lowest {what}: group {best['group']}, member {best['member']} "
                         f"({best[key]:.5g} at epoch {best['best_epoch']}).")  # fmt: skip
    spec = {"name": sweep.name, "groups": [vars(g) for g in sweep.groups]}
    atomic.write_text(out / "sweep.json", json.dumps(spec, indent=2, default=str) + "\n")
    atomic.write_text(out / "results.md", "\n".join(lines) + "\n")
    atomic.write_text(out / "results.csv", buf.getvalue())
