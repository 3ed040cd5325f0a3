"""Sweeps: one program for a grid, members equal to single runs, sharding over devices."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from toy import free_port, toy_corpus

from vfjax.config import ABLATION_SHAPES, get_config, override
from vfjax.data import build_train_data
from vfjax.labels import LabelParams
from vfjax.run import fit
from vfjax.sweep import member_hparams, run_sweep
from vfjax.sweeps import Group, Sweep
from vfjax.train import FIELDS, HParams, member_records, stack_members

CFG = override(get_config("tiny"), ["train.max_epochs=3", "train.patience=3", "train.lr=0.001"])
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def toy():
    return toy_corpus(n_episodes=16)


# The short form trains two epochs (one program for both is the claim), the long form three.
EPOCHS = [pytest.param(2, id="short"), pytest.param(3, id="full", marks=pytest.mark.long)]


@pytest.mark.slow
@pytest.mark.parametrize("epochs", EPOCHS)
@pytest.mark.parametrize("strategy", ["vmap", "map"])
def test_five_shape_ablation_is_one_program_and_member_i_equals_its_single_run(
    toy, tmp_path, strategy, epochs, monkeypatch
):
    import vfjax.sweep as S

    corpus, anns = toy
    cfg = override(CFG, [f"train.members={strategy}", f"train.max_epochs={epochs}"])
    sweep = Sweep(
        "ablation",
        "five shapes",
        (Group("shapes", members=tuple({"shape": s} for s in ABLATION_SHAPES)),),
    )
    # The sweep's own fit, its result kept (what a second fit of the five would return)
    results = []
    real_fit = S.fit
    monkeypatch.setattr(S, "fit", lambda *a, **k: results.append(real_fit(*a, **k)) or results[-1])
    rows = run_sweep(sweep, cfg, corpus, anns, 4, tmp_path / "sweep", log=lambda s: None)
    monkeypatch.undo()
    assert [r["shape"] for r in rows] == list(ABLATION_SHAPES)
    assert (tmp_path / "sweep" / "results.csv").exists() and (
        tmp_path / "sweep" / "results.md"
    ).exists()
    history = json.loads(json.dumps(rows))  # plain values only
    assert all(r["best_epoch"] >= 1 for r in history)

    data, split = build_train_data(corpus, anns, cfg, 4)
    hps = [member_hparams(cfg, {"shape": s}) for s in ABLATION_SHAPES]
    (together,) = results  # one fit: the five shapes in one run
    assert together.epochs_run == epochs
    assert together.n_traces == 1  # every epoch, five shapes, one compiled program
    i = 2  # cliff
    alone = fit(cfg, data, split, stack_members([hps[i]]), tmp_path / "one", log=lambda s: None)
    got = [h["val_mse"] for h in together.history if h["member"] == i]
    want = [h["val_mse"] for h in alone.history]
    np.testing.assert_allclose(got, want, rtol=1e-4)
    assert rows[i]["best_val_mse"] == pytest.approx(together.best_val_mse[i], rel=1e-4)


SHARDED = """
import json
import jax
from toy import toy_corpus
from vfjax.config import get_config, override
from vfjax.data import build_train_data
from vfjax.run import fit
from vfjax.sweep import member_hparams
from vfjax.train import stack_members
cfg = override(get_config("tiny"), {train!r})
corpus, anns = toy_corpus(n_episodes=16)
data, split = build_train_data(corpus, anns, cfg, 4)
hps = stack_members([member_hparams(cfg, {{"seed": s}}) for s in (0, 1)])
res = fit(cfg, data, split, hps, {out!r}, log=lambda s: None)
print(json.dumps({{"devices": jax.device_count(), "mse": res.best_val_mse}}))
"""


# Epochs of the runs below: one in the short form (training, validation and a checkpoint, each
# sharded), two in the long form.
SHORT_LONG = [pytest.param(1, id="short"), pytest.param(2, id="full", marks=pytest.mark.long)]


def train_settings(epochs):
    # tiny's one warm-up epoch must be shorter than the run: none in a run of one epoch
    return [
        f"train.max_epochs={epochs}",
        f"train.warmup_epochs={min(1, epochs - 1)}",
        "train.lr=0.001",
    ]


@pytest.mark.slow
@pytest.mark.parametrize("epochs", SHORT_LONG)
def test_members_shard_over_fake_cpu_devices(toy, tmp_path, epochs):
    path = os.pathsep.join([str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")])
    env = dict(
        os.environ,
        XLA_FLAGS="--xla_force_host_platform_device_count=2",
        JAX_PLATFORMS="cpu",
        PYTHONPATH=path.rstrip(os.pathsep),
    )
    code = SHARDED.format(out=str(tmp_path / "sharded"), train=train_settings(epochs))
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    sharded = json.loads(proc.stdout.strip().splitlines()[-1])
    assert sharded["devices"] == 2
    cfg = override(get_config("tiny"), train_settings(epochs))
    corpus, anns = toy
    data, split = build_train_data(corpus, anns, cfg, 4)
    hps = stack_members([member_hparams(cfg, {"seed": s}) for s in (0, 1)])
    single = fit(cfg, data, split, hps, tmp_path / "single", log=lambda s: None)
    np.testing.assert_allclose(sharded["mse"], single.best_val_mse, rtol=1e-4)


SIDE_BY_SIDE = """
import json, threading, time
import jax
from toy import toy_corpus
import vfjax.sweep as S
from vfjax.config import get_config, override
from vfjax.sweeps import Group, Sweep
calls = []
real_fit = S.fit
def spy(*args, devices=None, **kwargs):  # the real fit, its devices and times noted
    t0 = time.monotonic()
    result = real_fit(*args, devices=devices, **kwargs)
    calls.append({{"ids": [d.id for d in devices or []], "t": [t0, time.monotonic()]}})
    return result
S.fit = spy
cfg = override(get_config("tiny"), {train!r})
corpus, anns = toy_corpus(n_episodes=16)
sweep = Sweep("side", "two shapes", (
    Group("a", members=({{"seed": 0}}, {{"seed": 1}})),
    Group("b", overrides=("model.seq_len=4",), members=({{"seed": 2}}, {{"seed": 3}})),
))
together = S.run_sweep(sweep, cfg, corpus, anns, 4, {out!r} + "/together", log=lambda s: None)
side = calls[:]
calls.clear()
apart = S.run_sweep(sweep, cfg, corpus, anns, 4, {out!r} + "/apart", log=lambda s: None,
                    side_by_side=False)
print(json.dumps({{"devices": jax.device_count(), "side": side, "apart": calls,
                  "together": [r["best_val_mse"] for r in together],
                  "groups": [r["group"] for r in together],
                  "one_by_one": [r["best_val_mse"] for r in apart]}}))
"""


@pytest.mark.slow
@pytest.mark.parametrize("epochs", SHORT_LONG)
def test_groups_of_a_sweep_run_side_by_side_on_disjoint_devices(tmp_path, epochs):
    """Four (fake CPU) devices, two groups of two members with different static shapes: the two
    programs run at the same time, each on its own two devices, and give the results of the
    groups run one after another over all four."""
    path = os.pathsep.join([str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")])
    env = dict(
        os.environ,
        XLA_FLAGS="--xla_force_host_platform_device_count=4",
        JAX_PLATFORMS="cpu",
        PYTHONPATH=path.rstrip(os.pathsep),
    )
    code = SIDE_BY_SIDE.format(out=str(tmp_path), train=train_settings(epochs))
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["devices"] == 4 and got["groups"] == ["a", "a", "b", "b"]
    side = got["side"]
    assert len(side) == 2 and sorted(i for c in side for i in c["ids"]) == [0, 1, 2, 3]
    (a0, a1), (b0, b1) = (c["t"] for c in side)
    assert max(a0, b0) < min(a1, b1), "the two groups' runs did not overlap in time"
    assert [c["ids"] for c in got["apart"]] == [[], []]  # every device, one after another
    np.testing.assert_allclose(got["together"], got["one_by_one"], rtol=1e-4)


DISTRIBUTED = """
import json, sys
from vfjax.run import init_distributed
init_distributed({coordinator!r}, 2, int(sys.argv[1]))
import jax
from toy import toy_corpus
from vfjax.config import get_config, override
from vfjax.sweep import run_sweep
from vfjax.sweeps import Group, Sweep
cfg = override(get_config("tiny"), {train!r})
corpus, anns = toy_corpus(n_episodes=16)
sweep = Sweep("hosts", "two processes", (
    Group("two", members=({{"seed": 0}}, {{"seed": 1}})),
    Group("three", overrides=("model.seq_len=4",), members=tuple({{"seed": s}} for s in (2, 3, 4))),
))
rows = run_sweep(sweep, cfg, corpus, anns, 4, {out!r})
print(json.dumps({{"devices": jax.device_count(), "process": jax.process_index(),
                  "mse": [r["best_val_mse"] for r in rows]}}))
"""


@pytest.mark.slow
@pytest.mark.parametrize("epochs", SHORT_LONG)
def test_a_sweep_over_two_jax_processes_equals_the_single_process_sweep(toy, tmp_path, epochs):
    """Two processes on this machine (one CPU device each, gloo collectives), as two hosts would
    run: the two-member group sharded over both, the three-member one replicated (3 does not
    divide over 2 devices); every process's results equal the single-process sweep's (validation
    MSE to 1e-5); process 0 alone prints and writes results and history; the checkpoints restore
    in one process to the same weights (to 1e-3)."""
    path = os.pathsep.join([str(ROOT / "tests"), os.environ.get("PYTHONPATH", "")])
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=path.rstrip(os.pathsep))
    env.pop("XLA_FLAGS", None)
    out = tmp_path / "hosts"
    code = DISTRIBUTED.format(
        coordinator=f"127.0.0.1:{free_port()}", out=str(out), train=train_settings(epochs)
    )
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, str(i)],
            env=env,
            text=True,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        for i in (0, 1)
    ]
    outputs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, outputs, strict=True):
        assert p.returncode == 0, err[-3000:]
    got = [json.loads(o.strip().splitlines()[-1]) for o, _ in outputs]
    assert [g["process"] for g in got] == [0, 1] and all(g["devices"] == 2 for g in got)
    assert got[0]["mse"] == got[1]["mse"]
    assert "[hosts] group two" in outputs[0][0] and "[hosts]" not in outputs[1][0]

    from vfjax.sweeps import Group, Sweep

    cfg = override(get_config("tiny"), train_settings(epochs))
    corpus, anns = toy
    sweep = Sweep(
        "hosts",
        "one process",
        (
            Group("two", members=({"seed": 0}, {"seed": 1})),
            Group(
                "three",
                overrides=("model.seq_len=4",),
                members=tuple({"seed": s} for s in (2, 3, 4)),
            ),
        ),
    )
    # vmapped as the several-device run is (one CPU device alone would lax.map them)
    one = override(cfg, ["train.members=vmap"])
    rows = run_sweep(sweep, one, corpus, anns, 4, tmp_path / "one", log=lambda s: None)
    np.testing.assert_allclose(got[0]["mse"], [r["best_val_mse"] for r in rows], rtol=1e-5)
    written = (out / "results.csv").read_text().splitlines()
    assert len(written) == 1 + 5
    from vfjax.run import load_best_params

    for group, n, c in (("two", 2, cfg), ("three", 3, override(cfg, ["model.seq_len=4"]))):
        hist = (out / group / "chunk-0" / "history.csv").read_text().splitlines()
        assert len(hist) == 1 + epochs * n  # every epoch of every member, written once
        a = load_best_params(out / group / "chunk-0", c, n)
        b = load_best_params(tmp_path / "one" / group / "chunk-0", c, n)
        for x, y in zip(jax_leaves(a), jax_leaves(b), strict=True):
            # Adam's normalised steps make rounding differences of near-zero gradients (one
            # member per device against two on one) visible in the weights; the MSEs agree above
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-3)


def jax_leaves(tree):
    import jax

    return [np.asarray(x) for x in jax.tree.leaves(tree)]


def test_named_sweeps_are_well_formed():
    from vfjax.sweeps import SWEEPS

    assert {"label-ablation", "seq-len", "seeds", "hil-grid"} <= set(SWEEPS)
    for sweep in SWEEPS.values():
        for group in sweep.groups:
            cfg = override(get_config(sweep.base), list(group.overrides))
            for values in group.members:
                member_hparams(cfg, values)
    lengths = [
        override(get_config("paper-main"), list(g.overrides)).model.seq_len
        for g in SWEEPS["seq-len"].groups
    ]
    assert lengths == [8, 16, 32, 64]


def test_a_member_sets_and_records_every_swept_field_by_one_list_of_names():
    # The hil-grid's member values: a label setting (use_takeovers) beside HParams' own fields.
    cfg = get_config("tiny")
    values = [{"seed": 0, "use_takeovers": True}, {"seed": 1, "use_takeovers": False, "beta": 0.5}]
    records = member_records(stack_members([member_hparams(cfg, v) for v in values]))
    assert [r["use_takeovers"] for r in records] == [True, False]
    assert [r["beta"] for r in records] == [cfg.train.beta, 0.5]
    # The keys of runs written before every field was recorded, with the same values.
    first = list(records[0])
    assert first[:8] == [
        "seed", "lr", "weight_decay", "w_fail", "beta", "takeover_share", "label_shape", "gamma"
    ]  # fmt: skip
    assert records[0]["label_shape"] == 0 and records[0]["gamma"] == pytest.approx(0.99)
    assert len(first) == len(FIELDS)
    # A shape by name or index, a label value or a whole LabelParams: the same member.
    by_name = member_hparams(cfg, {"shape": "cliff", "gamma": 0.9})
    whole = HParams.from_config(cfg, labels=LabelParams.from_config(cfg.labels, shape=2, gamma=0.9))
    assert member_records(stack_members([by_name])) == member_records(stack_members([whole]))
    with pytest.raises(ValueError, match=r"unknown sweep value\(s\) \['gama'\]"):
        member_hparams(cfg, {"gama": 0.9})
