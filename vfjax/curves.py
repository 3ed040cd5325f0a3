"""Training curves where people look for them: the rows of `history.csv` as TensorBoard event
files, always, and as W&B runs when asked (docs/training.md).

`vfjax.run.fit` hands over each epoch's rows at the place it appends them to the history it
writes as `history.csv`, on the host after the epoch's one fetch (the jitted program stays
pure), so the three never disagree. One TensorBoard run per member, `RUN/tensorboard/member-K/`
(K: history.csv's `member`), so that `tensorboard --logdir RUN`, or a sweep's directory, lists
every member; the event files are written by TensorBoard's own writer (no torch, no tensorflow)
and are rewritten from the checkpoint's history when a run resumes, as `history.csv` is.

W&B (`Logs(wandb=True)`, `vf train --wandb`): one run per member, offline unless `WANDB_MODE`
says otherwise, its files in `RUN/wandb/`; `wandb` is imported only then. An offline run cannot
be resumed, so a resumed run starts new W&B runs and replays the history so far into them.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vfjax.formats.errors import VfError
from vfjax.rundir import HISTORY_COLUMNS, TENSORBOARD_DIR

# history.csv's column -> scalar tag (TensorBoard groups tags by what precedes the slash).
TAGS = {
    "loss": "train/loss",
    "loss_mc": "train/loss_mc",
    "loss_bin": "train/loss_bin",
    "val_mse": "val/mse",
    "val_mae": "val/mae",
    "val_loss_mc": "val/loss_mc",
    "val_loss_bin": "val/loss_bin",
    "windows_per_s": "speed/windows_per_s",
}
assert tuple(TAGS) == HISTORY_COLUMNS[2:], "every history column but epoch and member, in order"
WANDB_PROJECT = "vfjax"  # unless WANDB_PROJECT names another


@dataclass(frozen=True)
class Logs:
    """Where a run's curves go besides history.csv."""

    tensorboard: bool = True  # RUN/tensorboard/member-K/
    wandb: bool = False  # one W&B run per member in RUN/wandb/, offline unless WANDB_MODE says
    name: str | None = None  # what the runs are called (default: the run directory's name)
    group: str | None = None  # the W&B group (a sweep's name)


DEFAULT_LOGS = Logs()  # TensorBoard only


def wandb_mode() -> str:
    """W&B's mode: `WANDB_MODE`'s (online, offline, disabled, ...), else offline."""
    return os.environ.get("WANDB_MODE") or "offline"


def member_dir(run_dir: Path, member: int) -> Path:
    """A member's TensorBoard run."""
    return Path(run_dir) / TENSORBOARD_DIR / f"member-{member}"


class _Events:
    """One member's event file, through TensorBoard's writer (what torch.utils.tensorboard
    writes with): scalars as `simple_value`, which every TensorBoard reader shows."""

    def __init__(self, logdir: Path):
        from tensorboard.compat.proto import event_pb2, summary_pb2
        from tensorboard.summary.writer.event_file_writer import EventFileWriter

        self._event, self._summary = event_pb2.Event, summary_pb2.Summary
        self._writer = EventFileWriter(str(logdir))

    def text(self, tag: str, markdown: str) -> None:
        from tensorboard.plugins.text.metadata import create_summary_metadata
        from tensorboard.util.tensor_util import make_tensor_proto

        value = self._summary.Value(
            tag=tag,
            metadata=create_summary_metadata(display_name=tag, description=""),
            tensor=make_tensor_proto(markdown),
        )
        self._writer.add_event(
            self._event(wall_time=time.time(), step=0, summary=self._summary(value=[value]))
        )

    def scalars(self, values: dict[str, float], step: int, wall_time: float) -> None:
        summary = self._summary(
            value=[self._summary.Value(tag=t, simple_value=v) for t, v in values.items()]
        )
        self._writer.add_event(self._event(wall_time=wall_time, step=step, summary=summary))

    def flush(self) -> None:
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


def _wandb_runs(run_dir: Path, logs: Logs, cfg: dict[str, Any], members: list[dict[str, Any]]):
    import wandb

    name = logs.name or run_dir.name
    runs = []
    for m, record in enumerate(members):
        run = wandb.init(
            project=os.environ.get("WANDB_PROJECT") or WANDB_PROJECT,
            group=logs.group,
            name=name if len(members) == 1 else f"{name}/member-{m}",
            config={"member": m, **record, "run_dir": str(run_dir), "config": cfg},
            dir=str(run_dir),  # wandb writes into DIR/wandb/
            reinit="create_new",  # one run per member, side by side
            # the terminal belongs to the progress bars, and the members share it
            settings=wandb.Settings(console="off", silent=True),
            mode=wandb_mode(),
        )
        run.define_metric("*", step_metric="epoch")
        runs.append(run)
    return runs


class Curves:
    """The sinks of one `fit`: `log(rows)` after each epoch, `close()` at the end."""

    def __init__(
        self,
        run_dir: Path,
        logs: Logs,
        cfg_json: str,
        members: list[dict[str, Any]],
        history: Iterable[dict[str, Any]] = (),
    ):
        run_dir = Path(run_dir)
        self._events: list[_Events] = []
        self._wandb = []
        if logs.tensorboard:
            # A view of the history, like history.csv: written again whole when a run resumes.
            shutil.rmtree(run_dir / TENSORBOARD_DIR, ignore_errors=True)
            for m, record in enumerate(members):
                events = _Events(member_dir(run_dir, m))
                events.text("member", _markdown(m, record))
                self._events.append(events)
        if logs.wandb:
            try:
                self._wandb = _wandb_runs(run_dir, logs, json.loads(cfg_json), members)
            except Exception as e:  # wandb's own errors (no API key online, say): one line
                self.close(failed=True)
                import wandb

                if isinstance(e, wandb.errors.Error):
                    raise VfError(f"--wandb: W&B refused to start ({e})") from None
                raise
        self.log(history)

    def log(self, rows: Iterable[dict[str, Any]]) -> None:
        """History rows (`vfjax.rundir.HISTORY_COLUMNS`, and the time they were written)."""
        for row in rows:
            m, epoch = int(row["member"]), int(row["epoch"])
            values = {tag: float(row[col]) for col, tag in TAGS.items()}
            if self._events:
                self._events[m].scalars(values, epoch, row.get("wall_time") or time.time())
            if self._wandb:
                self._wandb[m].log({"epoch": epoch, **values})
        for events in self._events:
            events.flush()  # TensorBoard shows each epoch as it ends

    def close(self, failed: bool = False) -> None:
        for events in self._events:
            events.close()
        for run in self._wandb:
            run.finish(exit_code=1 if failed else 0)
        self._events, self._wandb = [], []


def _markdown(member: int, record: dict[str, Any]) -> str:
    rows = "\n".join(f"| {k} | {v} |" for k, v in record.items())
    return f"member {member}\n\n| hyperparameter | value |\n|---|---|\n{rows}"
