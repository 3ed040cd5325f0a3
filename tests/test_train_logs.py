"""Training curves where people look for them: `vf sweep` (and `vf train`, the same loop) writes
history.csv's numbers as TensorBoard event files, one TensorBoard run per member, and as offline
W&B runs with --wandb; both read back with the tools' own readers equal history.csv.

One small sweep (two members, two epochs of `tiny`, one compiled program) serves every test.
"""

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from toy import toy_corpus, toy_store
from typer.testing import CliRunner

from vfjax.cli import app
from vfjax.curves import TAGS, Curves, Logs, member_dir
from vfjax.rundir import HISTORY_FILE

SWEEP_FILE = """
from vfjax.sweeps import Group, Sweep

SWEEPS = {"two": Sweep("two", "two seeds", (Group("seeds", members=({"seed": 0}, {"seed": 1})),))}
"""


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    from vfjax.formats.annotations import EpisodeInfo, write_annotations
    from vfjax.formats.stages import get_task

    tmp = tmp_path_factory.mktemp("logs")
    corpus, anns = toy_corpus(n_episodes=12)
    toy_store(tmp / "store", corpus)
    infos = {
        e.episode: EpisodeInfo(e.episode, e.duration_s, None, e.source) for e in corpus.episodes
    }
    write_annotations(tmp / "annotations", anns, infos, get_task("sandwich"))
    (tmp / "sweeps.py").write_text(SWEEP_FILE)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("WANDB_MODE", "offline")  # `make test` exports WANDB_MODE=disabled
        mp.setenv("WANDB_ERROR_REPORTING", "false")  # nothing leaves the machine
        res = CliRunner().invoke(app, [str(a) for a in (
            "sweep", tmp / "store", "--out", tmp / "sweep", "--sweep", "two",
            "--sweep-file", tmp / "sweeps.py", "--config", "tiny",
            "--annotations", tmp / "annotations", "--set", "data.task=sandwich",
            "--set", "train.max_epochs=2", "--wandb",
        )])  # fmt: skip
    assert res.exit_code == 0, res.output
    assert f"tensorboard --logdir {tmp / 'sweep'}" in res.output
    assert "W&B (offline)" in res.output and "wandb sync" in res.output
    return tmp / "sweep"


def _history(run_dir: Path) -> list[dict[str, float]]:
    rows = csv.DictReader((run_dir / HISTORY_FILE).open())
    return [
        {k: (int(v) if k in ("epoch", "member") else float(v)) for k, v in r.items()} for r in rows
    ]


def _want(history, member: int) -> dict[str, list[tuple[int, float]]]:
    """history.csv's numbers of one member by tag, as (epoch, value) at the event files' float32."""
    rows = [r for r in history if r["member"] == member]
    return {
        tag: [(r["epoch"], float(np.float32(r[col]))) for r in rows] for col, tag in TAGS.items()
    }


def _scalars(accumulator) -> dict[str, list[tuple[int, float]]]:
    tags = accumulator.Tags()["scalars"]
    return {t: [(e.step, e.value) for e in accumulator.Scalars(t)] for t in tags}


def test_tensorboard_shows_one_run_per_member_with_the_numbers_of_history_csv(sweep):
    from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer

    # What `tensorboard --logdir SWEEP` finds: a run per member, named by its run and member.
    mux = EventMultiplexer().AddRunsFromDirectory(str(sweep))
    mux.Reload()
    names = {f"seeds/chunk-0/tensorboard/member-{m}" for m in (0, 1)}
    assert set(mux.Runs()) == names
    history = _history(sweep / "seeds" / "chunk-0")
    assert len(history) == 4  # two members, two epochs
    for m in (0, 1):
        got = _scalars(mux.GetAccumulator(f"seeds/chunk-0/tensorboard/member-{m}"))
        assert got == _want(history, m)
        assert got["val/mse"] != _want(history, 1 - m)["val/mse"]  # each its own member's
    text = mux.GetAccumulator("seeds/chunk-0/tensorboard/member-1").Tensors("member")
    assert b"| seed | 1 |" in text[0].tensor_proto.string_val[0]


def test_wandb_keeps_an_offline_run_per_member_with_the_numbers_of_history_csv(sweep):
    from wandb.proto import wandb_internal_pb2 as pb
    from wandb.sdk.internal.datastore import DataStore  # what `wandb sync` reads

    run_dir = sweep / "seeds" / "chunk-0"
    history = _history(run_dir)
    found = {}
    for path in sorted((run_dir / "wandb").glob("offline-run-*/run-*.wandb")):
        store, logged, config = DataStore(), [], {}
        store.open_for_scan(str(path))
        while (data := store.scan_data()) is not None:
            record = pb.Record()
            record.ParseFromString(data)
            if record.WhichOneof("record_type") == "history":
                items = record.history.item
                logged.append(
                    {i.key or "/".join(i.nested_key): json.loads(i.value_json) for i in items}
                )
            elif record.WhichOneof("record_type") == "run":
                config = {u.key: json.loads(u.value_json) for u in record.run.config.update}
                assert record.run.run_group == "two" and record.run.project == "vfjax"
                assert record.run.display_name == f"seeds/chunk-0/member-{config['member']}"
        found[config["member"]] = logged
    assert sorted(found) == [0, 1]
    for m, logged in found.items():
        rows = [r for r in history if r["member"] == m]
        assert [h["epoch"] for h in logged] == [r["epoch"] for r in rows]
        for h, r in zip(logged, rows, strict=True):
            assert {t: h[t] for t in TAGS.values()} == {t: r[c] for c, t in TAGS.items()}


def test_a_resumed_run_writes_its_event_files_again_from_the_checkpointed_history(sweep, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    # Curves alone (no jax): a run cut after epoch 2 with event files of epoch 3 already written
    # resumes from the checkpoint's two epochs; TensorBoard then shows those, nothing twice.
    history = _history(sweep / "seeds" / "chunk-0")
    members = [{"seed": 0}, {"seed": 1}]
    third = [{**r, "epoch": 3} for r in history[-2:]]
    cut = Curves(tmp_path, Logs(), "{}", members, history)
    cut.log(third)
    cut.close()
    Curves(tmp_path, Logs(), "{}", members, history).close()
    for m in (0, 1):
        accumulator = EventAccumulator(str(member_dir(tmp_path, m)))
        accumulator.Reload()
        assert _scalars(accumulator) == _want(history, m)
