"""The host loop around the jitted epoch: checkpoints, early stopping, history, resume.

A run trains M members (M = 1 for `vf train`, more for a sweep) as one compiled program (vmapped
over the members, or `lax.map`ped on a CPU: `train.members`). After every epoch it keeps each
member's best parameters (by validation MSE of `V_mc`, or the figure `train.select_on` names),
applies early stopping on the same figure as bookkeeping (a stopped member keeps its best; the
loop ends when all have stopped or `max_epochs` is reached), and checkpoints with Orbax. The run directory's files are
`vfjax.rundir`'s. Evaluation and export restore only the `best` item; `--resume` restores all three.
Each epoch's history rows also go to TensorBoard (and W&B when asked) through `vfjax.curves`,
from the place they are appended; a progress bar over the epochs shows on a terminal only.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
from tqdm import tqdm

from vfjax.config import SELECT_ON, Config
from vfjax.curves import DEFAULT_LOGS, Curves, Logs
from vfjax.data import Split, TrainData
from vfjax.formats import atomic
from vfjax.formats.errors import VfError, disk_full
from vfjax.ops import training_config
from vfjax.rundir import (
    ASSETS_FILE,
    CHECKPOINTS_DIR,
    CONFIG_FILE,
    DAMAGED_DIR,
    DIGESTS_FILE,
    HISTORY_COLUMNS,
    HISTORY_FILE,
    TENSORBOARD_DIR,
    WANDB_DIR,
    checkpoint_damage,
    checkpoint_steps,
    record_digests,
    set_aside,
    write_run_files,
)
from vfjax.train import HParams, make_train, member_records


class RunExistsError(VfError):
    pass


# Orbax's checkpoint operations are not safe to run at the same time from several threads of one
# process (their signalling keys collide: found when a sweep's groups ran side by side), so every
# CheckpointManager call of this module holds this lock; the epochs themselves run concurrently.
_ORBAX = threading.RLock()


# What a run directory holds before its first checkpoint (and the atomic writes' temporaries).
RUN_FILES = {
    *(n + s for n in (CONFIG_FILE, ASSETS_FILE, HISTORY_FILE, DIGESTS_FILE)
      for s in ("", atomic.TMP_SUFFIX)),
    CHECKPOINTS_DIR, TENSORBOARD_DIR, WANDB_DIR, DAMAGED_DIR,
}  # fmt: skip


@dataclasses.dataclass
class RunResult:
    run_dir: Path
    best_epoch: list[int]  # per member, 1-based (0: never validated)
    best_val_mse: list[float]  # V_mc's validation MSE at each member's kept checkpoint
    select_on: str  # the validation figure that chose the checkpoint (train.select_on)
    best_score: list[float]  # that figure at the kept checkpoint (= best_val_mse for val_mse)
    epochs_run: int
    history: list[dict[str, Any]]
    n_traces: int  # times jax traced the epoch in this call (1: one program for every epoch)


def _history_csv(history: list[dict[str, Any]]) -> str:
    buf = io.StringIO()
    # a row also keeps the time it was written (`wall_time`), which is no column; a selection
    # figure outside the usual columns (train.select_on=val_mse_mc_smooth) is one, last
    extra = [k for k in SELECT_ON if k not in HISTORY_COLUMNS and history and k in history[0]]
    writer = csv.DictWriter(
        buf, fieldnames=(*HISTORY_COLUMNS, *extra), lineterminator="\n", extrasaction="ignore"
    )
    writer.writeheader()
    writer.writerows(history)
    return buf.getvalue()


def has_checkpoint(out: Path) -> bool:
    """Whether a run directory holds a finished checkpoint: Orbax names one by its step, while
    one cut off as it was written is a temporary directory that does not count."""
    ckpt = Path(out) / "checkpoints"
    return ckpt.is_dir() and any(p.is_dir() and p.name.isdigit() for p in ckpt.iterdir())


# ------------------------------------------------------------------------- several processes
# One program over every device of every process (`jax.distributed`): each process reads the
# store itself, the members are sharded over the global mesh, and process 0 alone writes the run
# directory's own files (config, history, curves) and prints; Orbax writes each checkpoint once
# (every process saves its shards, the primary host the metadata).


def init_distributed(
    coordinator: str | None = None, num_processes: int | None = None, process_id: int | None = None
) -> None:
    """`jax.distributed.initialize`, before any JAX computation: with no arguments the cluster
    is detected (SLURM, Open MPI); else all three. On CPUs the processes' collectives are gloo's.
    """
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator, num_processes=num_processes, process_id=process_id
    )


def is_primary() -> bool:
    """Whether this process writes the run's own files and prints (always, in one process)."""
    return jax.process_index() == 0


def _agree(what: str, fn):
    """`fn()` on process 0 alone; the others wait for it and raise if it raised (with one
    process, just `fn()`). Returns fn's bool result on every process."""
    if jax.process_count() == 1:
        return fn()
    from jax.experimental import multihost_utils

    # Every process here first: none has yet done (or been refused) what comes before.
    multihost_utils.sync_global_devices(what)
    status, error = 0, None
    if is_primary():
        try:
            status = 2 if fn() else 1
        except BaseException as e:
            error = e
    status = int(multihost_utils.broadcast_one_to_all(np.int32(status)))
    if error is not None:
        raise error
    if status == 0:
        raise VfError(f"{what} failed on process 0 (its error is in process 0's output)")
    return status == 2


def _fetch(tree):
    """The values of a (possibly member-sharded, several-process) result on this host."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)


def prepare_run_dir(out: Path, *, resume: bool, force: bool) -> bool:
    """Create or reuse `out`; returns whether there is a checkpoint to resume from.

    `resume` of a run stopped before its first checkpoint (its directory holds nothing but a
    run's own files) starts it over: nothing in it was finished."""
    has_ckpt = has_checkpoint(out)
    if out.exists() and any(out.iterdir()):
        if force:
            shutil.rmtree(out)
        elif resume:
            if has_ckpt:
                return True
            if any(p.name not in RUN_FILES for p in out.iterdir()):
                raise RunExistsError(f"{out}: nothing to resume (no checkpoint); use --force")
            shutil.rmtree(out)
        else:
            raise RunExistsError(
                f"{out} exists; pass --resume to continue it or --force to start over"
            )
    elif resume and not out.exists():
        raise RunExistsError(f"{out}: nothing to resume (no such run)")
    out.mkdir(parents=True, exist_ok=True)
    return False


def member_sharding(n_members: int, devices=None):
    """(member-axis placement, replicated placement) over the devices, or None with one device.

    On a multi-GPU machine the same sweep then runs its members in parallel without code
    changes; with a member count the devices do not divide, everything stays on one device (on
    several processes, where every process must take part: replicated on every device).
    `devices`: a subset to run on (a sweep's groups run side by side on disjoint subsets).
    """
    from jax.sharding import AxisType, NamedSharding, PartitionSpec, SingleDeviceSharding

    if devices is not None and (len(devices) == 1 or n_members % len(devices)):
        one = SingleDeviceSharding(devices[0])
        return one, one
    n_dev = jax.device_count()
    if n_dev == 1 or (n_members % n_dev and jax.process_count() == 1):
        return None
    # Auto axes: XLA propagates the member sharding through gathers and the vmapped switch
    # (jax 0.10's default, explicit axes, asks for an output sharding on every gather).
    mesh = jax.make_mesh(
        (len(devices) if devices else n_dev,), ("members",), axis_types=(AxisType.Auto,),
        devices=devices,
    )  # fmt: skip
    replicated = NamedSharding(mesh, PartitionSpec())
    if n_members % n_dev:
        return replicated, replicated
    return NamedSharding(mesh, PartitionSpec("members")), replicated


def _one_device():
    from jax.sharding import SingleDeviceSharding

    return SingleDeviceSharding(jax.local_devices()[0])


def _put(tree, sharding):
    """Host values onto a global sharding. On several processes each holds the same values (it
    read the same store) and places its own devices' shards from them: jax.device_put would
    first check the values equal across processes, which arrays holding NaN never are."""
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)

    def put(x):
        x = np.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])

    return jax.tree.map(put, tree)


def member_strategy(cfg: Config) -> str:
    """ "vmap" or "map" (`train.members`; "auto": map on a single CPU device, else vmap)."""
    if cfg.train.members != "auto":
        return cfg.train.members
    single_cpu = jax.device_count() == 1 and jax.default_backend() == "cpu"
    return "map" if single_cpu else "vmap"


def members_epoch(trainer, strategy: str):
    """The epoch over stacked members: vmapped, or `lax.map`ped (one member after another in
    the same program: the same code, the same numbers, the memory of one member)."""
    if strategy == "vmap":
        return jax.vmap(trainer.epoch, in_axes=(0, 0, None))

    def mapped(state, members, data):
        return jax.lax.map(lambda sm: trainer.epoch(sm[0], sm[1], data), (state, members))

    return mapped


def traced(fn):
    """`fn` and a one-element list counting the times jax traced it (big_vision's
    `assert_max_traces`: the count runs in the Python body, which only a trace executes, so
    under `jax.jit` it counts the programs compiled)."""
    count = [0]

    @functools.wraps(fn)
    def counted(*args):
        count[0] += 1
        return fn(*args)

    return counted, count


def _process_0s_matmul(cfg: Config) -> Config:
    """Every process of a run trains in process 0's matmul (auto picks by each machine's own
    hardware and environment, and the members of one program must agree)."""
    if jax.process_count() == 1:
        return cfg
    from jax.experimental import multihost_utils

    mine = np.int32(cfg.model.matmul == "bfloat16")
    pick = "bfloat16" if int(multihost_utils.broadcast_one_to_all(mine)) else "float32"
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, matmul=pick))


def _matmul_as_trained(out: Path) -> str | None:
    """The matmul a run's config.json records (with `model.matmul=auto`, what auto picked where
    it started: a resumed run keeps it, on whatever machine it resumes)."""
    try:
        model = json.loads((out / CONFIG_FILE).read_text())["model"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    saved = model.get("matmul", "float32") if isinstance(model, dict) else None  # older: float32
    return saved if saved in ("float32", "bfloat16") else None


# Settings a resumed run may change without changing what it learns.
_RESUME_FREE = {"train.max_epochs", "train.patience", "train.members", "model.matmul"}


def _settings_changed(out: Path, cfg: Config) -> list[str]:
    """What of the label and training settings differs between the run's config.json and the
    configuration it is resumed with ("section.field: saved -> now"), say after a default
    changed; the run's file is kept as it is."""
    from vfjax.config import config_from_dict

    try:
        saved = config_from_dict(json.loads((out / CONFIG_FILE).read_text()))
    except (OSError, ValueError, KeyError, TypeError):
        return []
    changed = []
    for section in ("labels", "train", "model"):
        a, b = getattr(saved, section), getattr(cfg, section)
        for f in dataclasses.fields(a):
            name = f"{section}.{f.name}"
            if name not in _RESUME_FREE and getattr(a, f.name) != getattr(b, f.name):
                changed.append(f"{name}: {getattr(a, f.name)} -> {getattr(b, f.name)}")
    return changed


def fit(
    cfg: Config,
    data: TrainData,
    split: Split,
    members: HParams,
    out: Path,
    *,
    resume: bool = False,
    force: bool = False,
    assets: dict[str, Any] | None = None,
    max_epochs: int | None = None,
    logs: Logs = DEFAULT_LOGS,
    log=print,
    devices=None,
) -> RunResult:
    """Train the stacked `members` (leading axis M) on `data` and checkpoint into `out`.

    `logs`: where the curves go besides history.csv (TensorBoard by default; `vfjax.curves`).
    `devices`: the devices to run on (default: every device; `member_sharding`)."""
    out = Path(out).absolute()
    primary = is_primary()
    if not primary:  # process 0 prints and writes the run's own files
        log = lambda *_: None  # noqa: E731
    as_trained = _matmul_as_trained(out) if resume else None  # read before a restart clears it
    changed = _settings_changed(out, cfg) if resume else []
    resuming = _agree(f"preparing {out}", lambda: prepare_run_dir(out, resume=resume, force=force))
    if resume and not resuming:
        log(f"{out}: no checkpoint yet (stopped before its first epoch ended); starting it over")
    as_trained = as_trained if resuming else None
    if as_trained is not None and cfg.model.matmul not in ("auto", as_trained):
        raise VfError(
            f"{out}: the run trained with {as_trained} matmuls (its config.json); resuming it "
            f"with model.matmul={cfg.model.matmul} would change its precision midway; resume "
            f"with model.matmul=auto or {as_trained}, or start over with --force"
        )
    reselect = [c for c in changed if c.startswith("train.select_on:")]
    if resuming and reselect:
        raise VfError(
            f"{out}: the run keeps checkpoints by another validation figure ({reselect[0]}); "
            "its best so far cannot be compared with the new one: resume with its own "
            "train.select_on, or start over with --force"
        )
    cfg, precision = training_config(cfg, as_trained)
    cfg = _process_0s_matmul(cfg)
    log(precision)
    trainer = make_train(cfg, data)
    n_members = int(np.asarray(members.seed).shape[0])
    max_epochs = cfg.train.max_epochs if max_epochs is None else max_epochs
    patience = cfg.train.patience
    select_on = cfg.train.select_on  # the validation figure that keeps a checkpoint

    sharding = member_sharding(n_members, devices)
    place = (lambda tree: tree) if sharding is None else (lambda t: jax.device_put(t, sharding[0]))
    records = member_records(members)  # from the host values, before they are placed
    if sharding is not None:
        members, data = _put(members, sharding[0]), _put(data, sharding[1])
    init = jax.jit(jax.vmap(trainer.init))
    epoch_fn, traces = traced(members_epoch(trainer, member_strategy(cfg)))
    epoch_fn = jax.jit(epoch_fn, donate_argnums=0)

    @jax.jit
    def keep_best(best, params, improved):
        pick = lambda b, p: jnp.where(improved.reshape((-1,) + (1,) * (p.ndim - 1)), p, b)  # noqa: E731
        return jax.tree.map(pick, best, params)

    with _ORBAX:
        manager = ocp.CheckpointManager(
            out / "checkpoints",
            # a save cut off by a kill leaves a temporary directory, removed when the run resumes
            options=ocp.CheckpointManagerOptions(
                max_to_keep=2, create=True, cleanup_tmp_directories=True
            ),
            item_names=("state", "best", "meta"),
        )
    # Restored straight onto this run's devices (each process its shards), whatever devices
    # saved it: a sweep of several hosts resumes on one, and the other way round.
    target = _one_device() if sharding is None else sharding[0]
    abstract_state = jax.tree.map(
        lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=target),
        jax.eval_shape(init, members),
    )
    if resuming:
        step = _newest_intact(out, manager, log)
        with _ORBAX:
            restored = manager.restore(
                step,
                args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract_state),
                    best=ocp.args.StandardRestore(abstract_state.params),
                    meta=ocp.args.JsonRestore(),
                ),
            )
        state, best, meta = place(restored.state), place(restored.best), restored.meta
        meta.setdefault("best_score", list(meta["best_val_mse"]))  # a run from before the field
        log(f"resuming {out} after epoch {meta['epoch']}")
        if changed:
            log(
                "warning: resumed with settings other than its config.json's (which stays as "
                "written), so the epochs from here learn from them: " + "; ".join(changed)
            )
    else:
        if primary:
            write_run_files(out, cfg, vars(split), records, assets)
        state = place(init(members))
        best = place(jax.tree.map(jnp.copy, state.params))
        meta = {
            "epoch": 0,
            "best_val_mse": [float("inf")] * n_members,
            "best_score": [float("inf")] * n_members,
            "best_epoch": [0] * n_members,
            "since_best": [0] * n_members,
            "history": [],
        }

    windows_per_epoch = trainer.steps_per_epoch * cfg.train.batch_size * n_members
    stopped = lambda: all(s >= patience for s in meta["since_best"])  # noqa: E731
    if meta["epoch"] >= max_epochs or stopped():  # nothing left to train (a finished run)
        with _ORBAX:
            manager.close()
        if primary:
            _catch_up(out, cfg, records, meta["history"], logs)
        return _result(out, meta, traces[0], select_on)
    try:
        curves = Curves(out, logs, cfg.to_json(), records, meta["history"]) if primary else None
    except BaseException:
        with _ORBAX:
            manager.close()
        raise
    bar = tqdm(
        total=max_epochs, initial=meta["epoch"], desc=logs.name or out.name, unit="epoch",
        disable=None if primary else True, leave=None, file=sys.stderr, dynamic_ncols=True,
    )  # fmt: skip
    first, failed = True, True
    try:
        while meta["epoch"] < max_epochs and not stopped():
            t0 = time.perf_counter()
            state, metrics = epoch_fn(state, members, data)
            metrics = _fetch(metrics)  # the only host fetch of the epoch
            rate = windows_per_epoch / (time.perf_counter() - t0)
            meta["epoch"] += 1
            epoch = meta["epoch"]
            mse = np.asarray(metrics["val_mse"])
            score = np.asarray(metrics[select_on])
            improved = np.zeros(n_members, bool)
            rows, now = [], time.time()  # the time is for TensorBoard's time axes, no column
            for m in range(n_members):
                if meta["since_best"][m] >= patience:
                    continue  # stopped: bookkeeping only, its best is kept
                if score[m] < meta["best_score"][m]:
                    improved[m] = True
                    meta["best_score"][m] = float(score[m])
                    meta["best_val_mse"][m] = float(mse[m])
                    meta["best_epoch"][m] = epoch
                    meta["since_best"][m] = 0
                else:
                    meta["since_best"][m] += 1
                row = {k: float(np.asarray(metrics[k])[m]) for k in HISTORY_COLUMNS[2:-1]}
                row[select_on] = float(score[m])  # the figure that keeps checkpoints
                rows.append(
                    {"epoch": epoch, "member": m, **row, "windows_per_s": rate, "wall_time": now}
                )
            meta["history"] += rows
            best = keep_best(best, state.params, improved)
            with _ORBAX:
                manager.save(
                    epoch,
                    args=ocp.args.Composite(
                        state=ocp.args.StandardSave(state),
                        best=ocp.args.StandardSave(best),
                        meta=ocp.args.JsonSave(meta),
                    ),
                )
                manager.wait_until_finished()
            if primary:
                record_digests(out)  # what tells this checkpoint damaged later from intact
                atomic.write_text(out / HISTORY_FILE, _history_csv(meta["history"]))
                curves.log(rows)  # the rows just written to history.csv, nothing recomputed
            i = int(np.argmin(meta["best_score"]))
            with tqdm.external_write_mode():  # the line goes above the bar, not through it
                log(
                    f"epoch {epoch:3d}/{max_epochs}  loss {float(np.mean(metrics['loss'])):.4f}  "
                    f"{select_on} {float(np.min(score)):.5f}  best {meta['best_score'][i]:.5f} "
                    f"@{meta['best_epoch'][i]}  {rate:,.0f} windows/s"
                    + ("  (this epoch includes compiling)" if first else "")
                )
            bar.set_postfix({f"best_{select_on}": f"{meta['best_score'][i]:.5f}"}, refresh=False)
            bar.update()
            first = False
        failed = False
    finally:
        bar.close()
        if curves is not None:
            curves.close(failed)
        # After a full disk, closing the manager waits on Orbax's failed background writes,
        # whose threads then print a traceback each: the caller is about to stop (vf exits).
        if not disk_full(sys.exc_info()[1]):
            with _ORBAX:
                manager.close()
    return _result(out, meta, traces[0], select_on)


def _newest_intact(out: Path, manager, log) -> int:
    """The newest checkpoint of `out` whose files are those that were saved; each damaged one
    newer than it is set aside (damaged-checkpoints/, kept) and said so."""
    for step in checkpoint_steps(out):
        damage = checkpoint_damage(out, step)
        if damage is None:
            return step
        _agree(f"setting aside checkpoint {step}", lambda s=step: bool(set_aside(out, s)))
        log(
            f"warning: {out}'s checkpoint of epoch {step} is damaged ({damage}); it is set "
            f"aside in {out / DAMAGED_DIR}, and the run resumes from the one before it"
        )
        with _ORBAX:
            manager.reload()
    raise VfError(
        f"{out}: no intact checkpoint to resume from (each was damaged on disk and is set aside "
        f"in {out / DAMAGED_DIR}); start the run over with --force"
    )


def _catch_up(out: Path, cfg: Config, records: list, history: list, logs: Logs) -> None:
    """history.csv (and the curves) of a finished run, where a kill came between the last
    checkpoint and their writes: rewritten from the checkpoint's history, as a resume does."""
    path = out / HISTORY_FILE
    text = _history_csv(history)
    if path.is_file() and path.read_text() == text:
        return
    atomic.write_text(path, text)
    Curves(out, logs, cfg.to_json(), records, history).close()


def _result(out: Path, meta: dict[str, Any], n_traces: int, select_on: str) -> RunResult:
    return RunResult(
        run_dir=out,
        best_epoch=list(meta["best_epoch"]),
        best_val_mse=list(meta["best_val_mse"]),
        select_on=select_on,
        best_score=list(meta["best_score"]),
        epochs_run=meta["epoch"],
        history=meta["history"],
        n_traces=n_traces,
    )


def load_best_params(run_dir: Path, cfg: Config, n_members: int = 1):
    """The `best` item of a run's latest checkpoint (inference parameters, stacked by member)."""
    from vfjax.model import init_params

    run_dir = Path(run_dir).absolute()
    with _ORBAX:
        manager = ocp.CheckpointManager(
            run_dir / "checkpoints", item_names=("state", "best", "meta")
        )
    one = jax.eval_shape(lambda k: init_params(cfg.model, k), jax.random.key(0))
    # onto this process's first device, whatever devices (or hosts) saved it
    abstract = jax.tree.map(
        lambda x: jax.ShapeDtypeStruct((n_members, *x.shape), x.dtype, sharding=_one_device()),
        one,
    )
    step = manager.latest_step()
    damage = checkpoint_damage(run_dir, step) if step is not None else None
    if damage is not None:
        with _ORBAX:
            manager.close()
        raise VfError(
            f"{run_dir}: its latest checkpoint (epoch {step}) is damaged: {damage}; "
            f"`vf train ... --out {run_dir} --resume` sets it aside and resumes from the one "
            "before it"
        )
    with _ORBAX:
        restored = manager.restore(
            step, args=ocp.args.Composite(best=ocp.args.StandardRestore(abstract))
        )
        manager.close()
    return restored.best
