"""What the paper-experiment scripts share: inputs from a store, tables, the report file."""

from __future__ import annotations

import argparse
import json
import math
import shutil
import time
from pathlib import Path
from typing import Any

from vfjax.config import get_config, override


def parser(doc: str, default_config: str = "sim-aloha") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--store", required=True, help="feature store (vf extract of vf sim data)")
    p.add_argument("--out", required=True, type=Path, help="experiment directory (replaced)")
    p.add_argument("--config", default=default_config, help="base configuration")
    p.add_argument(
        "--set", dest="set_", action="append", default=[], help="section.field=value override"
    )
    p.add_argument("--epochs", type=int, default=20, help="train.max_epochs for every run")
    p.add_argument("--n-boot", type=int, default=500, help="bootstrap resamples in evaluation")
    p.add_argument("--annotations", nargs="*", type=Path, help="annotation dir per dataset")
    p.add_argument(
        "--val-fraction", type=float, default=0.3,
        help="held-out share of each episode kind (vf sim's episodes.csv), seeded",
    )  # fmt: skip
    return p


def episode_kinds(fs, anns) -> dict[int, tuple[str, str]]:
    """(source, kind) of every annotated store episode: vf sim's `episodes.csv` (source expert,
    rollout or hil; kind clean, retry, collapse, stuck, takeover, expert, ...) where a dataset
    has one, else the store's source tag and the annotated outcome."""
    import csv

    ep = fs.episodes
    tables = {}
    for d, src in enumerate(fs.meta["sources"]):
        table = Path(src["root"]) / "annotations" / "episodes.csv"
        if table.is_file():
            with table.open() as f:
                for row in csv.DictReader(f):
                    tables[(d, int(row["episode"]))] = (row["source"], row["kind"])
    out = {}
    for i in range(fs.n_episodes):
        e = int(ep["episode"][i])
        if e in anns:
            key = (int(ep["dataset"][i]), int(ep["episode_index"][i]))
            out[e] = tables.get(key, (str(ep["source"][i]), anns[e].outcome))
    return out


def hil_episodes(fs, corpus, anns) -> set[int]:
    """Store episode ids of the human-in-the-loop episodes among `anns`: vf sim's `hil` source
    (its episodes.csv, else the store's source tag, `episode_kinds`), and any
    episode whose takeover flag is set anywhere."""
    flagged = {
        rec.episode
        for rec in corpus.episodes
        if corpus.takeover[rec.first_row : rec.first_row + rec.n_rows].any()
    }
    kinds = episode_kinds(fs, anns)
    return {e for e, (source, _) in kinds.items() if source == "hil" or e in flagged}


def stratified_val(
    fs, anns, fraction: float, seed: int = 0, sources: tuple[str, ...] | None = None
) -> list[int]:
    """Validation (or held-out) episodes: `fraction` of each episode kind (vf sim's
    `episodes.csv`: clean, retry, collapse, stuck, takeover, expert), so the set has every kind;
    without that table, of each outcome. `sources`: only episodes of those sources (expert,
    rollout, hil). Store episode ids, sorted."""
    import numpy as np

    by_kind: dict[str, list[int]] = {}
    for e, (source, kind) in episode_kinds(fs, anns).items():
        if sources is None or source in sources:
            by_kind.setdefault(kind, []).append(e)
    rng = np.random.default_rng(seed)
    val = []
    for key in sorted(by_kind):
        ids = by_kind[key]
        k = max(1, round(fraction * len(ids))) if len(ids) >= 2 else 0
        val += [int(x) for x in rng.permutation(ids)[:k]]
    return sorted(val)


def add_heldout_fraction(p: argparse.ArgumentParser, what: str) -> None:
    """`--heldout-fraction` (default 0.25) of the experiments that hold out rollouts for `what`."""
    p.add_argument(
        "--heldout-fraction", type=float, default=0.25,
        help=f"share of each rollout kind held out for {what} (neither trains nor selects a "
        "model), seeded",
    )  # fmt: skip


def heldout_rollouts(fs, anns, args) -> tuple[list[int], dict, list[int]]:
    """(held-out rollout episodes, the annotations without them, validation episodes): the
    held-out set is `args.heldout_fraction` of each rollout kind (seed 1, apart from
    validation's seed 0), scoring only; validation, `args.val_fraction` of the rest, selects
    the models."""
    heldout = stratified_val(fs, anns, args.heldout_fraction, seed=1, sources=("rollout",))
    if not heldout:
        raise SystemExit(f"{args.store}: no rollout episodes to hold out")
    rest = {e: a for e, a in anns.items() if e not in set(heldout)}
    return heldout, rest, stratified_val(fs, rest, args.val_fraction)


def with_split(pred, episodes, name: str):
    """The predictions with `episodes`' split renamed `name` (an experiment's held-out set,
    which the run counts as training or left-out episodes by the annotations it is evaluated
    against), so that `evaluate(pred, split=name)` scores them alone."""
    import dataclasses

    import numpy as np

    keep = set(episodes)
    eps = [dataclasses.replace(e, split=name) if e.episode in keep else e for e in pred.episodes]
    split = np.asarray(pred.columns["split"]).astype(object)
    for e in eps:
        if e.episode in keep:
            split[e.rows] = name
    columns = dict(pred.columns, split=split.astype(str))
    return dataclasses.replace(pred, columns=columns, episodes=eps)


def inputs(args):
    """(store, config, stages, annotations) as `vf train` builds them."""
    from vfjax.data import store_annotations
    from vfjax.formats.stages import get_task
    from vfjax.formats.store import open_store

    fs = open_store(args.store)
    widths = [
        f"model.n_views={fs.n_views}",
        f"model.view_dim={fs.view_dim}",
        f"model.state_dim={fs.meta['state_dim']}",
    ]
    base = get_config(args.config)
    # A shorter budget than the paper's 100 epochs scales the warm-up with it (5 of 100).
    warmup = max(1, round(base.train.warmup_epochs * args.epochs / base.train.max_epochs))
    budget = [
        f"train.warmup_epochs={min(warmup, args.epochs - 1)}",
        f"train.max_epochs={args.epochs}",
    ]
    if args.epochs > base.train.warmup_epochs:
        budget.reverse()
    cfg = override(base, widths + budget + args.set_)
    stages = get_task(cfg.data.task)
    anns, _ = store_annotations(fs, stages, args.annotations)
    return fs, cfg, stages, anns


def run_assets(args, fs, stages, annotations=None) -> dict[str, Any]:
    """The assets a run records, as `vf train` writes them (`vfjax.rundir.run_assets`), for
    the annotation directories `annotations`, else `--annotations`, else none."""
    from vfjax.rundir import run_assets as assets

    dirs = annotations if annotations is not None else args.annotations
    return assets(fs, stages, args.store, dirs)


def fresh(out: Path) -> Path:
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    return out


def fmt(x: Any, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    if isinstance(x, float):
        return f"{x:.2e}" if 0 < abs(x) < 1e-2 else f"{x:.{digits}f}"
    return str(x)


def table(header: list[str], rows: list[list[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(c) for c in r) + " |" for r in rows]
    return lines


def write_report(out: Path, title: str, command: str, body: list[str], meta: dict) -> Path:
    lines = [f"# {title}", "", "Command:", "", "```bash", command, "```", "", *body, ""]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(json.dumps(meta, indent=2, default=str) + "\n")
    return path


class Clock:
    def __init__(self):
        self.t0 = time.perf_counter()

    def __str__(self):
        return f"{time.perf_counter() - self.t0:.0f} s"
