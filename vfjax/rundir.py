"""A run directory, written by `vf train` / `vf sweep` and read by evaluation, export and
weights: its files and their one reader (docs/training.md).

    config.json         the configuration (`vfjax.config.Config.to_json`)
    assets.json         what evaluation and export need besides weights: the feature store
                        (`url` and its header `meta`), the encoder, the task, the annotation
                        directories, the split, each member's hyperparameters
    history.csv         one line per member and epoch (`HISTORY_COLUMNS`)
    checkpoints/N/      Orbax: `state` (to resume), `best` (inference parameters), `meta`
    checkpoint_digests.json   the sha256 of every file of each checkpoint, written once Orbax
                        has finished it: what tells a checkpoint damaged on disk (a flipped
                        byte, a truncated file) from an intact one (`checkpoint_damage`)
    damaged-checkpoints/N/    a damaged checkpoint, set aside when `--resume` went back to the
                        newest intact one
    tensorboard/member-K/   history.csv's numbers as TensorBoard event files (`vfjax.curves`)
    wandb/              W&B's runs, one per member, with `vf train --wandb`

No jax here (only the standard library and the jax-free config and formats), so that reading a
run's records costs nothing; the checkpoint itself is restored by `vfjax.run.load_best_params`.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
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
DIGESTS_FILE = "checkpoint_digests.json"
DAMAGED_DIR = "damaged-checkpoints"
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


# ------------------------------------------------------------------ checkpoints' integrity
# Orbax checks a checkpoint's structure but not its bytes: a flipped byte in an array's chunk is
# read back as another number. So once a checkpoint is finished, the sha256 of each of its files
# goes into checkpoint_digests.json (each checkpoint's digests written once, never recomputed,
# so damage after the save is never taken in), and a checkpoint is checked against them before
# it is restored. A checkpoint without digests (one from a version before them, or one whose
# digests a kill prevented) cannot be checked and is trusted; a file missing, added or
# different is damage.


def checkpoint_steps(run_dir: Path) -> list[int]:
    """The finished checkpoints of a run, newest first."""
    ckpt = Path(run_dir) / CHECKPOINTS_DIR
    if not ckpt.is_dir():
        return []
    return sorted(
        (int(p.name) for p in ckpt.iterdir() if p.is_dir() and p.name.isdigit()), reverse=True
    )


def _file_digests(step_dir: Path) -> dict[str, str]:
    out = {}
    for path in sorted(step_dir.rglob("*")):
        if path.is_file():
            h = hashlib.sha256()
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            out[path.relative_to(step_dir).as_posix()] = h.hexdigest()
    return out


def _read_digests(run_dir: Path) -> dict[str, dict[str, str]]:
    try:
        digests = json.loads((Path(run_dir) / DIGESTS_FILE).read_text())
    except (OSError, ValueError):
        return {}
    return digests if isinstance(digests, dict) else {}


def record_digests(run_dir: Path) -> None:
    """Digests of each finished checkpoint that has none yet; those of checkpoints Orbax has
    since deleted are dropped."""
    run_dir = Path(run_dir)
    old = _read_digests(run_dir)
    steps = checkpoint_steps(run_dir)
    new = {
        str(s): old.get(str(s)) or _file_digests(run_dir / CHECKPOINTS_DIR / str(s)) for s in steps
    }
    if new != old:
        atomic.write_json(run_dir / DIGESTS_FILE, new)


def checkpoint_damage(run_dir: Path, step: int) -> str | None:
    """None for an intact checkpoint (or one without digests); else what is wrong with it, in
    words that name the file."""
    run_dir = Path(run_dir)
    want = _read_digests(run_dir).get(str(step))
    if not want:
        return None
    step_dir = run_dir / CHECKPOINTS_DIR / str(step)
    have = _file_digests(step_dir)
    for name in sorted(set(want) | set(have)):
        where = step_dir / name
        if name not in have:
            return f"{where} is missing"
        if name not in want:
            return f"{where} was not in it when it was saved"
        if have[name] != want[name]:
            return f"{where} is not the file that was saved (its sha256 differs: damaged on disk)"
    return None


def set_aside(run_dir: Path, step: int) -> Path:
    """Move a damaged checkpoint out of Orbax's way, into damaged-checkpoints/ (kept, not
    deleted: nothing written is lost); returns where it went."""
    run_dir = Path(run_dir)
    dest = run_dir / DAMAGED_DIR / f"{step}-{time.strftime('%Y%m%d-%H%M%S')}"
    dest.parent.mkdir(exist_ok=True)
    shutil.move(str(run_dir / CHECKPOINTS_DIR / str(step)), dest)
    digests = _read_digests(run_dir)
    if digests.pop(str(step), None) is not None:
        atomic.write_json(run_dir / DIGESTS_FILE, digests)
    return dest
