"""`model.matmul=auto` and the split of the training precision from the inference precision.

auto trains in bfloat16 where the hardware has fast bf16 matmuls and in float32 elsewhere (a
capability check, `vfjax.ops.pick_matmul`); whatever the model trained in, validation,
prediction, evaluation and export run in float32, so the offline figures are the served float32
twin's to 1e-5. The rest of the suite pins auto to float32 (`VFJAX_MATMUL`, tests/conftest.py)
so that its tolerances do not depend on the CPU that runs it; here the variable is moved.
"""

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toy import toy_corpus, toy_store

from vfjax.config import ConfigError, ModelConfig, config_from_dict, get_config, override
from vfjax.data import build_train_data, features_for
from vfjax.evaluate import evaluate
from vfjax.formats.errors import VfError
from vfjax.model import ValueFormer, inference_config
from vfjax.ops import MATMUL_ENV, cpu_flags, matmul_of, pick_matmul, training_config
from vfjax.predict import predict
from vfjax.run import fit, load_best_params
from vfjax.rundir import load_run
from vfjax.train import HParams, stack_members
from vfjax.windows import window_rows

CFG = override(get_config("tiny"), ["train.max_epochs=3", "train.patience=3", "train.lr=0.003"])


def test_the_default_is_auto_and_a_wrong_value_is_refused():
    assert ModelConfig().matmul == "auto"
    assert get_config("paper-main").model.matmul == "auto"
    with pytest.raises(ConfigError, match=r"model\.matmul must be auto, float32 or bfloat16"):
        override(CFG, ["model.matmul=float16"])


@pytest.mark.parametrize(
    "backend, flags, cc, want",
    [
        ("cpu", {"avx2", "avx512f", "amx_bf16", "amx_tile"}, None, "bfloat16"),  # AMX
        ("cpu", {"avx2", "avx512f", "avx512_bf16"}, None, "bfloat16"),  # AVX-512 BF16 (Zen 4)
        ("cpu", {"avx2", "avx512f", "avx512bw"}, None, "float32"),  # AVX-512 alone
        ("cpu", set(), None, "float32"),  # no flags known (not Linux)
        ("gpu", set(), "9.0", "bfloat16"),  # H100
        ("cuda", set(), "8.6", "bfloat16"),  # RTX 30x0
        ("gpu", set(), "7.0", "float32"),  # V100: no bf16 tensor cores
        ("gpu", set(), None, "float32"),
        ("tpu", set(), None, "bfloat16"),
    ],
)
def test_auto_picks_bf16_only_where_the_hardware_has_fast_bf16_matmuls(backend, flags, cc, want):
    pick, why = pick_matmul(backend, flags, cc)
    assert pick == want and why


def test_cpu_flags_are_read_from_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: X\nflags\t\t: fpu avx512f avx512_bf16\n\n")
    assert cpu_flags(info) == {"fpu", "avx512f", "avx512_bf16"}
    assert cpu_flags(tmp_path / "missing") == frozenset()


def test_the_environment_pins_what_auto_picks_and_explicit_values_win(monkeypatch):
    monkeypatch.setenv(MATMUL_ENV, "bfloat16")
    cfg, line = training_config(CFG)
    assert cfg.model.matmul == "bfloat16" and matmul_of("auto") == "bfloat16"
    assert (
        f"{MATMUL_ENV}=bfloat16" in line and "validation, prediction and export in float32" in line
    )
    explicit, line = training_config(override(CFG, ["model.matmul=float32"]))
    assert explicit.model.matmul == "float32" and "model.matmul=float32" in line
    monkeypatch.setenv(MATMUL_ENV, "fp8")
    with pytest.raises(ConfigError, match=f"{MATMUL_ENV} must be float32 or bfloat16"):
        training_config(CFG)
    monkeypatch.delenv(MATMUL_ENV)
    assert matmul_of("auto") in ("float32", "bfloat16")  # the machine's own pick
    assert inference_config(cfg.model).matmul == "float32"


@pytest.fixture(scope="module")
def bf16_run(tmp_path_factory):
    """A two-member run trained by `model.matmul=auto` where auto picks bfloat16."""
    tmp = tmp_path_factory.mktemp("bf16")
    corpus, anns = toy_corpus()
    fs = toy_store(tmp / "store", corpus)
    data, split = build_train_data(corpus, anns, CFG, n_stages=4)
    members = stack_members([HParams.from_config(CFG, seed=s) for s in (0, 1)])
    lines = []
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(MATMUL_ENV, "bfloat16")
        result = fit(
            CFG, data, split, members, tmp / "run",
            assets={"store": {"url": str(tmp / "store")}, "encoder": fs.provenance()},
            log=lines.append,
        )  # fmt: skip
    return tmp / "run", fs, anns, data, split, result, lines


@pytest.mark.slow
def test_a_bf16_trained_run_validates_predicts_and_exports_in_float32(bf16_run, tmp_path):
    run_dir, fs, anns, data, _, result, lines = bf16_run
    assert lines[0] == (
        f"training matmuls in bfloat16 (model.matmul=auto: {MATMUL_ENV}=bfloat16); "
        "validation, prediction and export in float32"
    )
    # The run records the pick, not "auto": it evaluates, exports and resumes as trained.
    assert json.loads((run_dir / "config.json").read_text())["model"]["matmul"] == "bfloat16"
    run = load_run(run_dir)
    assert run.cfg.model.matmul == "bfloat16"

    pred = predict(run, fs, anns, 4)
    # Validation ran in float32 as prediction does: each member's best validation MSE comes
    # back from its predictions (the same windows, labels, parameters and precision).
    m = evaluate(pred, n_boot=0)
    for k in range(2):
        assert m.members[k].mse == pytest.approx(result.best_val_mse[k], rel=1e-4)

    # The predictions are the float32 model's, not the bf16 one's it trained as.
    best = load_best_params(run_dir, run.cfg, n_members=2)
    rows = jnp.asarray([0, 5, 17, 40, 41, 90, 133], jnp.int32)
    win = window_rows(rows, data.first_row[rows], CFG.model.seq_len)
    x = (data.features[win].astype(jnp.float32), data.state[win], data.time[win])
    f32 = ValueFormer(inference_config(run.cfg.model))
    bf16 = ValueFormer(run.cfg.model)
    for k in range(2):
        params = {"params": jax.tree.map(lambda a, k=k: a[k], best)}
        want = np.asarray(jax.nn.sigmoid(f32.apply(params, *x)[0]))
        as_trained = np.asarray(jax.nn.sigmoid(bf16.apply(params, *x)[0]))
        got = pred.member_v_mc[k, np.asarray(rows)]
        np.testing.assert_allclose(got, want, atol=1e-6)
        # bf16 is visibly another model: ten times the agreement above, at the least (by how
        # much depends on the weights: one member's largest difference was 7.5e-5 here)
        assert np.max(np.abs(as_trained - want)) > 1e-5


@pytest.mark.slow
@pytest.mark.torch
def test_a_bf16_trained_run_serves_equal_to_its_offline_predictions(bf16_run, tmp_path):
    torch = pytest.importorskip("torch")
    from features.model_torch import load_exported
    from vfjax.export import export_run

    run_dir, fs, anns, data, _, _, _ = bf16_run
    run = load_run(run_dir)
    pred = predict(run, fs, anns, 4)
    export_run(run_dir, tmp_path / "export", member=1)
    twin, _ = load_exported(tmp_path / "export")
    rows = np.arange(0, int(data.features.shape[0]), 7)
    win = np.asarray(window_rows(jnp.asarray(rows), data.first_row[rows], CFG.model.seq_len))
    x = (np.asarray(data.features)[win].astype(np.float32), np.asarray(data.state)[win],
         np.asarray(data.time)[win])  # fmt: skip
    with torch.inference_mode():
        t_mc, t_bin = twin(*(torch.from_numpy(a) for a in x))
    np.testing.assert_allclose(torch.sigmoid(t_mc).numpy(), pred.member_v_mc[1, rows], atol=1e-5)
    np.testing.assert_allclose(
        1.0 - torch.sigmoid(t_bin).numpy(), pred.member_p_fail[1, rows], atol=1e-5
    )


@pytest.mark.slow
def test_a_resumed_run_keeps_the_matmul_it_started_with(bf16_run, tmp_path, monkeypatch):
    src, _, _, data, split, _, _ = bf16_run
    run_dir = tmp_path / "run"
    shutil.copytree(src, run_dir)
    monkeypatch.setenv(MATMUL_ENV, "float32")  # auto would now pick float32
    members = stack_members([HParams.from_config(CFG, seed=s) for s in (0, 1)])
    # An explicit other precision would change the run's midway: refused, nothing written.
    before = sorted(p.name for p in (run_dir / "checkpoints").iterdir())
    with pytest.raises(VfError, match=r"trained with bfloat16 matmuls.*model\.matmul=float32"):
        fit(override(CFG, ["model.matmul=float32"]), data, split, members, run_dir, resume=True,
            max_epochs=4, log=lambda s: None)  # fmt: skip
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir()) == before
    lines = []
    fit(CFG, data, split, members, run_dir, resume=True, max_epochs=4, log=lines.append)
    assert lines[0] == (
        "training matmuls in bfloat16 (model.matmul=auto: as the run started); "
        "validation, prediction and export in float32"
    )
    # Started over (--force), the run takes this machine's pick again.
    lines = []
    fit(CFG, data, split, members, run_dir, force=True, max_epochs=1, log=lines.append)
    assert lines[0] == f"training matmuls in float32 (model.matmul=auto: {MATMUL_ENV}=float32)"
    assert json.loads((run_dir / "config.json").read_text())["model"]["matmul"] == "float32"


def test_a_run_from_before_the_setting_trained_in_float32():
    d = CFG.to_dict()
    del d["model"]["matmul"]
    assert config_from_dict(d).model.matmul == "float32"


def test_auto_gives_the_training_program_bf16_inputs_where_it_picks_bf16(monkeypatch):
    x = jnp.ones((2, 3), jnp.float16)
    monkeypatch.setenv(MATMUL_ENV, "bfloat16")
    assert features_for(x, ModelConfig()).dtype == jnp.bfloat16
    assert features_for(x, inference_config(ModelConfig())).dtype == jnp.float32
    monkeypatch.setenv(MATMUL_ENV, "float32")
    assert features_for(x, ModelConfig()).dtype == jnp.float32


def test_vf_train_refuses_a_bad_environment_value_before_reading_anything(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from vfjax.cli import app

    monkeypatch.setenv(MATMUL_ENV, "fp8")
    for cmd in (["train", str(tmp_path / "no-store"), "--out", str(tmp_path / "run")],
                ["sweep", str(tmp_path / "no-store"), "--out", str(tmp_path / "sw"),
                 "--sweep", "seeds"]):  # fmt: skip
        res = CliRunner().invoke(app, cmd)
        assert res.exit_code == 2, res.output
        assert f"{MATMUL_ENV} must be float32 or bfloat16, got 'fp8'" in res.output
        assert "Traceback" not in res.output
    assert not (tmp_path / "run").exists() and not (tmp_path / "sw").exists()


def _dot_precisions(jaxpr) -> list[str]:
    """The precision of every dot_general in a jaxpr, sub-jaxprs (scan, jit, map) included."""
    out = []
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "dot_general":
            out.append(str(eqn.params["precision"]))
        for v in eqn.params.values():
            for sub in v if isinstance(v, tuple | list) else (v,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns"):
                    out += _dot_precisions(inner)
    return out


def test_inference_is_traced_at_full_precision_and_training_at_the_default():
    from vfjax.model import init_params
    from vfjax.predict import _predict_fn
    from vfjax.train import make_train

    corpus, anns = toy_corpus()
    data, _ = build_train_data(corpus, anns, CFG, n_stages=4)
    trainer = make_train(CFG, data)
    hp = HParams.from_config(CFG)
    params = init_params(CFG.model, jax.random.key(0))
    evaluate_ = jax.make_jaxpr(lambda p: trainer.evaluate(p, hp, data))(params).jaxpr
    stacked = jax.tree.map(lambda a: a[None], params)
    rows = jnp.arange(256, dtype=jnp.int32)
    predict_ = jax.make_jaxpr(_predict_fn(CFG, 128))(
        stacked, data.features, data.state, data.time, data.first_row, rows
    ).jaxpr
    for jaxpr in (evaluate_, predict_):
        found = _dot_precisions(jaxpr)
        assert found and all("HIGHEST" in p for p in found), found
    state = trainer.init(hp)
    epoch = jax.make_jaxpr(lambda s: trainer.epoch(s, hp, data))(state).jaxpr
    found = _dot_precisions(epoch)
    assert any("HIGHEST" not in p for p in found)  # the training steps: JAX's default


def test_rocm_and_cuda_devices_are_told_apart(monkeypatch):
    import vfjax.ops as ops

    class Client:
        platform_version = "rocm 6.2.41133"

    class Device:
        client = Client()
        compute_capability = "gfx90a"

    monkeypatch.delenv(MATMUL_ENV)
    monkeypatch.setattr(ops.jax, "devices", lambda *a: [Device()])
    monkeypatch.setattr(ops.jax, "default_backend", lambda: "gpu")
    ops._machine_matmul.cache_clear()
    try:
        assert ops.machine_matmul() == ("bfloat16", "a ROCm GPU")
        ops._machine_matmul.cache_clear()
        Client.platform_version, Device.compute_capability = "PJRT C API\ncuda 12080", "7.0"
        assert ops.machine_matmul()[0] == "float32"  # a V100
    finally:
        ops._machine_matmul.cache_clear()


def test_every_process_trains_in_process_0s_pick(monkeypatch):
    from jax.experimental import multihost_utils

    import vfjax.run as run

    f32 = override(CFG, ["model.matmul=float32"])
    assert run._process_0s_matmul(f32) is f32  # one process: its own pick
    monkeypatch.setattr(run.jax, "process_count", lambda: 2)
    monkeypatch.setattr(multihost_utils, "broadcast_one_to_all", lambda x: np.int32(1))
    assert run._process_0s_matmul(f32).model.matmul == "bfloat16"


@pytest.mark.slow
def test_a_resume_that_starts_over_or_reads_an_older_run(bf16_run, tmp_path, monkeypatch):
    src, _, _, data, split, _, _ = bf16_run
    members = stack_members([HParams.from_config(CFG, seed=s) for s in (0, 1)])
    # No checkpoint yet: the run starts over, with this machine's pick, not the record's.
    monkeypatch.setenv(MATMUL_ENV, "float32")
    fresh = tmp_path / "fresh"
    shutil.copytree(src, fresh)
    shutil.rmtree(fresh / "checkpoints")
    lines = []
    fit(CFG, data, split, members, fresh, resume=True, max_epochs=1, log=lines.append)
    assert "no checkpoint yet" in lines[0]
    assert lines[1] == f"training matmuls in float32 (model.matmul=auto: {MATMUL_ENV}=float32)"
    # A run from before the setting (no matmul in its config.json) trained in float32.
    monkeypatch.setenv(MATMUL_ENV, "bfloat16")
    old = tmp_path / "old"
    shutil.copytree(src, old)
    cfg = json.loads((old / "config.json").read_text())
    del cfg["model"]["matmul"]
    (old / "config.json").write_text(json.dumps(cfg))
    lines = []
    fit(CFG, data, split, members, old, resume=True, max_epochs=4, log=lines.append)
    assert lines[0].startswith(
        "training matmuls in float32 (model.matmul=auto: as the run started)"
    )
