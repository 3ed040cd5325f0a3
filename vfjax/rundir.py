"""A run directory, written by `vf train` / `vf sweep` and read by evaluation, export and
weights: its files and their one reader (docs/training.md).

    config.json         the configuration (`vfjax.config.Config.to_json`)
    assets.json         what evaluation and export need besides weights: the feature store
                        (`url` and its header `meta`), the encoder, the task, the annotation
                        directories, the split, each member's hyperparameters
    history.csv         one line per member and epoch (`HISTORY_COLUMNS`)
    checkpoints/N/      Orbax: `state` (to resume), `best` (inference parameters), `meta`
    tensorboard/member-K/   history.csv's numbers as TensorBoard event files (`vfjax.curves`)
    wandb/              W&B's runs, one per member, with `vf train --wandb`

No jax here (only the standard library and the jax-free config and formats), so that reading a
run's records costs nothing; the checkpoint itself is restored by `vfjax.run.load_best_params`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vfjax.config import Config, config_from_dict
from vfjax.formats import atomic
from vfjax.formats.errors import VfError

CONFIG_FILE = "config.json"
ASSETS_FILE = "assets.json"
HISTORY_FILE = "history.csv"
CHECKPOINTS_DIR = "checkpoints"
TENSORBOARD_DIR = "tensorboard"
WANDB_DIR = "wandb"  # wandb's own name for the folder it makes in the directory it is given
HISTORY_COLUMNS = (
    "epoch", "member", "loss", "loss_mc", "loss_bin",
    "val_mse", "val_mae", "val_loss_mc", "val_loss_bin", "windows_per_s",
)  # fmt: skip


class RunDirError(VfError):
    """A directory that is not (or not yet) a run."""


def run_assets(fs, stages, store_url: str, annotations=None) -> dict[str, Any]:
    """The assets a run records about its inputs: the store (its URL and header, so that
    export and evaluation work without it), the encoder, the task (its name and the whole
    vocabulary, so that a task file need not be passed again) and the annotation
    directories (None: each dataset's own `annotations/`)."""
    return {
        "store": {"url": str(store_url), "meta": fs.meta},
        "encoder": fs.provenance(),
        "task": stages.name,
        "task_stages": stages.to_dict(),  # the whole vocabulary: a task file's is not registered
        "annotations": [str(a) for a in annotations] if annotations else None,
    }


def write_run_files(out: Path, cfg: Config, split: dict[str, Any], members, assets) -> None:
    """config.json and assets.json of a new run (`members`: one dict of hyperparameters each)."""
    atomic.write_text(Path(out) / CONFIG_FILE, cfg.to_json() + "\n")
    info = {"split": split, "members": members, **(assets or {})}
    atomic.write_json(Path(out) / ASSETS_FILE, info, default=str)


@dataclass(frozen=True)
class RunInfo:
    """A run directory's configuration and assets (no weights)."""

    run_dir: Path
    cfg: Config
    assets: dict[str, Any]

    @property
    def members(self) -> list[dict[str, Any]]:
        return list(self.assets.get("members") or [{}])

    @property
    def n_members(self) -> int:
        return len(self.members)

    @property
    def encoder(self) -> str:
        return str(self.assets.get("encoder", "unknown encoder"))

    @property
    def store_url(self) -> str | None:
        return (self.assets.get("store") or {}).get("url")

    @property
    def task(self) -> str:
        return self.assets.get("task") or self.cfg.data.task

    def stages(self):
        """The run's task (vfjax.formats.stages.TaskStages): the one it was trained with, kept in
        assets.json, or for a run of an older version the registered task of its name."""
        from vfjax.formats.stages import get_task, task_from_dict

        kept = self.assets.get("task_stages")
        if kept is None:
            return get_task(self.task)
        return task_from_dict(kept, f"{self.run_dir}/{ASSETS_FILE} task_stages")

    def store_meta(self) -> dict[str, Any]:
        """The feature store's header: kept in assets.json by `vf train`, else read from the
        store the run names (a run written by an older version)."""
        store = self.assets.get("store") or {}
        if isinstance(store.get("meta"), dict):
            return store["meta"]
        url = store.get("url")
        if not url:
            raise RunDirError(f"{self.run_dir}/{ASSETS_FILE} records no feature store")
        from vfjax.formats.store import StoreError, open_store

        try:
            return open_store(url).meta
        except StoreError as e:
            raise RunDirError(
                f"{self.run_dir}/{ASSETS_FILE} keeps no store header and the store it names "
                f"cannot be read ({e})"
            ) from e


def load_run(run_dir: str | Path, *, need_checkpoint: bool = True) -> RunInfo:
    """The run in `run_dir`; a RunDirError names what is missing."""
    run_dir = Path(run_dir).absolute()
    for name in (CONFIG_FILE, ASSETS_FILE):
        if not (run_dir / name).is_file():
            raise RunDirError(
                f"{run_dir}: not a run directory (no {name}); train one with vf train"
            )
    if need_checkpoint and not (run_dir / CHECKPOINTS_DIR).is_dir():
        raise RunDirError(f"{run_dir}: no checkpoints yet (has training run an epoch?)")
    try:
        cfg = config_from_dict(json.loads((run_dir / CONFIG_FILE).read_text()))
        assets = json.loads((run_dir / ASSETS_FILE).read_text())
    except json.JSONDecodeError as e:
        raise RunDirError(f"{run_dir}: a run file is not JSON ({e})") from e
    if not isinstance(assets, dict):
        raise RunDirError(f"{run_dir}/{ASSETS_FILE}: not a JSON object")
    return RunInfo(run_dir, cfg, assets)
