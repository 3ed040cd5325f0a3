"""`vf export`: the numpy-only safetensors writer, the key map, and JAX <-> PyTorch parity."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toy import free_port, toy_corpus
from typer.testing import CliRunner

from vfjax.cli import app
from vfjax.config import get_config, override
from vfjax.data import build_train_data
from vfjax.export import export_run, flax_to_torch, key_map, torch_shapes, torch_to_flax
from vfjax.formats.export import ExportError, read_safetensors, write_safetensors
from vfjax.model import ValueFormer, inference_config, init_params, time_dim
from vfjax.run import fit, load_best_params
from vfjax.train import HParams, stack_members
from vfjax.windows import window_rows

CFG = override(get_config("tiny"), ["train.max_epochs=2", "train.lr=0.003"])
STORE_META = {
    "views": [
        {"name": "cam_high", "camera": "observation.images.cam_high", "box": None},
        {"name": "roi", "camera": "observation.images.cam_high", "box": [0.3, 0.2, 0.7, 0.8]},
    ],
    "view_dim": 32,
    "state_dim": 14,
    "state_key": "observation.state",
    "stride_s": 0.5,
    "encoder": {
        "name": "dinov3-custom",
        "size": None,
        "weights": None,
        "weights_format": None,
        "weights_sha256": None,
        "random_init": True,
        "seed": 0,
        "resolution": 32,
        "patch_size": 16,
        "view_dim": 32,
        "compute_dtype": "float32",
    },
}
runner = CliRunner()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A trained two-member run of the tiny model (members differ by seed)."""
    corpus, anns = toy_corpus()
    data, split = build_train_data(corpus, anns, CFG, n_stages=4)
    members = stack_members([HParams.from_config(CFG, seed=s) for s in (0, 1)])
    out = tmp_path_factory.mktemp("run") / "run"
    fit(
        CFG, data, split, members, out,
        assets={"store": {"url": "none", "meta": STORE_META}, "task": "toy"}, log=lambda s: None,
    )  # fmt: skip
    return out


def test_safetensors_written_by_hand_loads_with_safetensors(tmp_path):
    from safetensors.numpy import load_file

    rng = np.random.default_rng(0)
    tensors = {
        "a.weight": rng.normal(size=(3, 5)).astype(np.float32),
        "b": np.arange(7, dtype=np.int64),
        "scalar": np.array(2.5, np.float32),
        "empty": np.zeros((0, 4), np.float32),
    }
    write_safetensors(tmp_path / "t.safetensors", tensors, {"format": "test"})
    loaded = load_file(str(tmp_path / "t.safetensors"))
    assert loaded.keys() == tensors.keys()
    for k, v in tensors.items():
        assert loaded[k].dtype == v.dtype and loaded[k].shape == v.shape
        np.testing.assert_array_equal(loaded[k], v)
    back, meta = read_safetensors(tmp_path / "t.safetensors")
    assert meta == {"format": "test"}
    for k, v in tensors.items():
        np.testing.assert_array_equal(back[k], v)
    assert (tmp_path / "t.safetensors").stat().st_size % 8 == 0
    # A file cut short is refused with the tensor named, not read as a shorter array.
    raw = (tmp_path / "t.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(raw[:-8])
    with pytest.raises(ExportError, match="spans bytes"):
        read_safetensors(tmp_path / "cut.safetensors")


def test_key_map_is_complete_and_transposes_the_kernels():
    cfg = CFG.model
    params = init_params(cfg, jax.random.key(0))
    state = flax_to_torch(params, cfg)
    n_leaves = len(jax.tree.leaves(params))
    assert len(key_map(cfg)) == len(state) == n_leaves == len(torch_shapes(cfg)) == 35
    assert {k: v.shape for k, v in state.items()} == torch_shapes(cfg)
    kernel = np.asarray(params["layers_0"]["self_attn"]["in_proj"]["kernel"])  # [D, 3D]
    np.testing.assert_array_equal(state["layers.0.self_attn.in_proj_weight"], kernel.T)
    np.testing.assert_array_equal(
        state["mc_head.norm0.weight"], np.asarray(params["mc_head"]["norm0"]["scale"])
    )
    back = torch_to_flax(state, cfg)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(back), strict=True):
        np.testing.assert_array_equal(np.asarray(a), b)
    # The paper's model: same map, Table I's shapes.
    big = get_config("paper-main").model
    shapes = torch_shapes(big)
    assert shapes["vision_proj.weight"] == (256, 6 * 1024)
    assert sum(int(np.prod(s)) for s in shapes.values()) == 3_459_586


def test_a_params_tree_that_does_not_match_the_config_is_refused():
    params = init_params(CFG.model, jax.random.key(0))
    bad = dict(params)
    bad.pop("time_proj")
    with pytest.raises(ExportError, match="missing"):
        flax_to_torch(bad, CFG.model)


def _inputs(cfg, n_rows=40, seed=0):
    """Windows from a random two-episode 'store', left-padded at each episode's start."""
    rng = np.random.default_rng(seed)
    feats = rng.normal(size=(n_rows, cfg.n_views * cfg.view_dim)).astype(np.float32)
    state = rng.normal(size=(n_rows, cfg.state_dim)).astype(np.float32)
    tfeat = rng.uniform(size=(n_rows, time_dim(cfg))).astype(np.float32)
    rows = np.array([0, 1, 3, 7, 12, 20, 21, 25, 39])
    first = np.where(rows >= 20, 20, 0)
    win = np.asarray(window_rows(jnp.asarray(rows), jnp.asarray(first), cfg.seq_len))
    return feats[win], state[win], tfeat[win]


@pytest.mark.torch
def test_jax_and_torch_agree_on_a_trained_checkpoint(run_dir, tmp_path):
    torch = pytest.importorskip("torch")
    from features.model_torch import ValueFormerEnsemble, ValueFormerTorch, load_exported

    cfg = CFG.model
    best = load_best_params(run_dir, CFG, n_members=2)
    model = ValueFormer(inference_config(cfg))  # what prediction runs
    f, s, t = _inputs(cfg)
    short = tuple(x[:, -3:] for x in (f, s, t))  # windows shorter than seq_len
    for member in (0, 1):
        out = tmp_path / f"m{member}"
        config = export_run(run_dir, out, member=member)
        assert config["members"] == [member] and config["n_tensors"] == 35
        twin, _ = load_exported(out)
        assert isinstance(twin, ValueFormerTorch)
        assert {k: tuple(v.shape) for k, v in twin.state_dict().items()} == torch_shapes(cfg)
        params = jax.tree.map(lambda x, m=member: x[m], best)
        for x in ((f, s, t), short):
            j_mc, j_bin = model.apply({"params": params}, *map(jnp.asarray, x))
            with torch.inference_mode():
                t_mc, t_bin = twin(*(torch.from_numpy(a) for a in x))
                # The twin's last-token form (the training benchmark's PyTorch baseline for
                # vfjax's lever) gives the same outputs.
                l_mc, l_bin = twin(*(torch.from_numpy(a) for a in x), last_token_only=True)
            np.testing.assert_allclose(l_mc.numpy(), t_mc.numpy(), atol=1e-5)
            np.testing.assert_allclose(l_bin.numpy(), t_bin.numpy(), atol=1e-5)
            for a, b in ((j_mc, t_mc), (j_bin, t_bin)):
                a, b = np.asarray(a), b.numpy()
                assert np.max(np.abs(a - b)) <= 1e-5, np.max(np.abs(a - b))
                sa, sb = 1 / (1 + np.exp(-a)), 1 / (1 + np.exp(-b))
                assert np.max(np.abs(sa - sb)) <= 1e-5
    # The two members are different models, and the ensemble export holds both.
    config = export_run(run_dir, tmp_path / "ens", ensemble=True)
    assert config["members"] == [0, 1] and config["n_tensors"] == 70
    ens, _ = load_exported(tmp_path / "ens")
    assert isinstance(ens, ValueFormerEnsemble)
    with torch.inference_mode():
        e_mc, _ = ens(*(torch.from_numpy(a) for a in (f, s, t)))
    for m in (0, 1):
        params = jax.tree.map(lambda x, m=m: x[m], best)
        j_mc, _ = model.apply({"params": params}, *map(jnp.asarray, (f, s, t)))
        assert np.max(np.abs(np.asarray(j_mc) - e_mc[m].numpy())) <= 1e-5
    assert not np.allclose(e_mc[0].numpy(), e_mc[1].numpy())


def test_vf_export_threshold_default_and_from_evaluation(run_dir, tmp_path):
    res = runner.invoke(app, ["export", str(run_dir), "--out", str(tmp_path / "a")])
    assert res.exit_code == 0, res.output
    config = json.loads((tmp_path / "a" / "config.json").read_text())
    assert config["alert"]["threshold"] == 0.5
    assert config["alert"]["threshold_source"] == "default"
    assert config["model"]["seq_len"] == 8 and config["time_features"] == "paper"
    assert config["cameras"] == ["observation.images.cam_high"] and config["stride_s"] == 0.5
    assert "RANDOM-INITIALISED" in config["encoder_provenance"]
    # The paper's time features need each episode's length: the export says so.
    assert "warning: this critic uses the paper's time features" in res.stderr
    assert "--config paper-live" in res.stderr
    # Nothing of this machine: no absolute path anywhere in what is shared.
    text = (tmp_path / "a" / "config.json").read_text()
    assert str(run_dir) not in text and str(tmp_path) not in text
    assert config["run"] == {
        "name": "run", "config_name": CFG.name, "task": "toy", "v_mc_learnt": True,
    }  # fmt: skip
    # An existing export is kept unless --force.
    res = runner.invoke(app, ["export", str(run_dir), "--out", str(tmp_path / "a")])
    assert res.exit_code == 2 and "--force" in res.output
    (run_dir / "eval").mkdir(exist_ok=True)
    metrics = {
        "alert": {"threshold": 0.37, "rule": "matched-fpr", "fpr": 0.05,
                  "conformal_threshold": 0.6, "sustain_samples": 2}
    }  # fmt: skip
    (run_dir / "eval" / "metrics.json").write_text(json.dumps(metrics))
    try:
        res = runner.invoke(app, ["export", str(run_dir), "--out", str(tmp_path / "a"), "--force"])
        assert res.exit_code == 0, res.output
        alert = json.loads((tmp_path / "a" / "config.json").read_text())["alert"]
        assert alert["threshold"] == 0.37 and alert["conformal_threshold"] == 0.6
        assert alert["threshold_source"] == "eval/metrics.json" and alert["fpr"] == 0.05
        assert alert["sustain_samples"] == 2
        # An evaluation that matched no threshold (no frame to match the rate on): the default,
        # and the export says why.
        metrics["alert"]["threshold"] = None
        (run_dir / "eval" / "metrics.json").write_text(json.dumps(metrics))
        res = runner.invoke(app, ["export", str(run_dir), "--out", str(tmp_path / "a"), "--force"])
        assert res.exit_code == 0, res.output
        alert = json.loads((tmp_path / "a" / "config.json").read_text())["alert"]
        assert alert["threshold"] == 0.5 and alert["rule"] == "default"
        assert alert["threshold_source"].startswith("default (eval/metrics.json matched none")
        assert "alert threshold 0.5 (default (eval/metrics.json matched none" in res.output
        # --force replaces an export, never a directory holding anything else (the run, say).
        res = runner.invoke(app, ["export", str(run_dir), "--out", str(run_dir), "--force"])
        assert res.exit_code == 2 and "other files than an export" in res.output
        assert (run_dir / "config.json").is_file() and (run_dir / "checkpoints").is_dir()
    finally:
        (run_dir / "eval" / "metrics.json").unlink()
    res = runner.invoke(
        app, ["export", str(run_dir), "--out", str(tmp_path / "b"), "--member", "2"]
    )
    assert res.exit_code == 2 and "--member 2: the run has 2 member(s)" in res.output
    res = runner.invoke(app, ["export", str(tmp_path / "nowhere"), "--out", str(tmp_path / "c")])
    assert res.exit_code == 2 and "not a run directory" in res.output


def test_an_export_names_encoder_weights_by_file_not_by_path():
    from vfjax.export import _portable_encoder

    enc = {"name": "dinov3-vit-l16", "weights": "/home/me/models/dinov3-vitl16", "seed": None}
    assert _portable_encoder(enc) == {**enc, "weights": "dinov3-vitl16"}
    assert _portable_encoder({"name": "x", "weights": None}) == {"name": "x", "weights": None}


def test_vf_export_runs_without_torch(run_dir, tmp_path):
    code = (
        "import sys\n"
        "from vfjax.cli import app\n"
        f"app(['export', {str(run_dir)!r}, '--out', {str(tmp_path / 'x')!r}], standalone_mode=False)\n"
        "bad = [m for m in ('torch', 'transformers', 'lerobot') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    assert (tmp_path / "x" / "model.safetensors").is_file()


def test_export_and_client_never_import_torch_or_jax_at_import():
    code = (
        "import sys, vfjax.export, vfjax.client\n"
        "bad = [m for m in ('torch', 'jax', 'flax', 'transformers') if m in sys.modules]\n"
        "assert not bad, bad\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


@pytest.mark.torch
def test_the_server_averages_an_ensemble_exports_members(run_dir, tmp_path):
    pytest.importorskip("torch")
    from features.dinov3 import dinov3_config, load_model
    from features.encoders import ViewEncoder
    from features.serve import Critic, ServeOptions, export_views
    from vfjax.formats.wire import pack

    config = export_run(run_dir, tmp_path / "ens", ensemble=True)
    tiny = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2)
    model, info = load_model(None, random_init=True, config=dinov3_config("vit-s16", **tiny))
    encoder = ViewEncoder(model, info, export_views(config), 32)
    critic = Critic(tmp_path / "ens", encoder, ServeOptions(threshold=0.0, sustain=2))
    session = critic.new_session()
    rng = np.random.default_rng(0)
    for k in range(3):
        tick = {
            "images": {"observation.images.cam_high": rng.integers(0, 256, (40, 56, 3), np.uint8)},
            "state": rng.normal(size=14).astype(np.float32),
            "timestamp": 0.5 * k,
        }
        reply = critic.handle(session, pack(tick))
        assert reply["type"] == "value", reply
        members = reply["members"]
        assert len(members["v_mc"]) == 2 and members["v_mc"][0] != members["v_mc"][1]
        assert reply["v_mc"] == pytest.approx(np.mean(members["v_mc"]), abs=1e-7)
        assert reply["p_fail"] == pytest.approx(np.mean(members["p_fail"]), abs=1e-7)
        # Above a zero threshold on every tick; the alert needs two ticks in a row.
        assert reply["above_threshold"] and reply["alert"] == (k >= 1)
        assert reply["window"] == k + 1
    assert critic.metadata(session)["members"] == 2


@pytest.mark.torch
def test_a_tick_that_fails_in_the_head_leaves_the_session_as_it_was(run_dir, tmp_path):
    pytest.importorskip("torch")
    from features.dinov3 import dinov3_config, load_model
    from features.encoders import ViewEncoder
    from features.serve import Critic, ServeOptions, export_views
    from vfjax.formats.wire import pack

    config = export_run(run_dir, tmp_path / "one")
    tiny = dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=2)
    model, info = load_model(None, random_init=True, config=dinov3_config("vit-s16", **tiny))
    encoder = ViewEncoder(model, info, export_views(config), 32)
    critic = Critic(tmp_path / "one", encoder, ServeOptions())
    rng = np.random.default_rng(1)
    cam = "observation.images.cam_high"
    ticks = [
        pack(
            {
                "images": {cam: rng.integers(0, 256, (40, 56, 3), np.uint8)},
                "state": rng.normal(size=14).astype(np.float32),
                "timestamp": 0.5 * k,
            }
        )
        for k in range(3)
    ]
    clean = critic.new_session()
    want = [critic.handle(clean, t) for t in ticks]
    session = critic.new_session()
    critic.handle(session, ticks[0]), critic.handle(session, ticks[1])
    head = critic.model

    def out_of_memory(*args):
        raise RuntimeError("CUDA out of memory (simulated)")

    critic.model = out_of_memory
    reply = critic.handle(session, ticks[2])
    assert reply["type"] == "error" and "out of memory" in reply["error"]
    assert session.tick == 2 and len(session.feats) == 2 and session.last_t == 0.5
    critic.model = head
    again = critic.handle(session, ticks[2])  # the same tick, retried, is answered as if new
    assert again["type"] == "value" and again["tick"] == 2
    assert again["v_mc"] == pytest.approx(want[2]["v_mc"], abs=1e-6)
    assert again["p_fail"] == pytest.approx(want[2]["p_fail"], abs=1e-6)


# ------------------------------------------------------------------ the export on the Hub


def _export(run_dir, out, *args):
    res = runner.invoke(app, ["export", str(run_dir), "--out", str(out), *args])
    assert res.exit_code == 0, res.output
    return json.loads((out / "config.json").read_text())


def test_an_export_is_a_hub_model_repository_without_the_encoder(run_dir, tmp_path):
    from huggingface_hub import ModelCard, metadata_load

    from vfjax.formats.export import EXPORT_FILES, TYPE

    out = tmp_path / "critic"
    config = _export(run_dir, out, "--dataset", "my-lab/aloha-demo")
    # Exactly the repository's files: the frozen encoder's weights are never copied, the one
    # tensor file holds the head's keys only, and config.json records the encoder by name.
    assert sorted(p.name for p in out.iterdir()) == sorted(EXPORT_FILES)
    tensors, _ = read_safetensors(out / "model.safetensors")
    assert set(tensors) == set(torch_shapes(CFG.model))
    assert config["type"] == TYPE == "valueformer"
    assert config["encoder"]["name"] == "dinov3-custom" and config["encoder"]["weights"] is None
    assert (out / "training_config.json").read_text() == (run_dir / "config.json").read_text()
    # Hugging Face's own parsers read the card's metadata.
    card = ModelCard.load(out / "README.md")
    meta = metadata_load(out / "README.md")
    assert meta == card.data.to_dict()
    assert card.data.library_name == "vfjax" and card.data.pipeline_tag == "robotics"
    assert {"vfjax", "valueformer", "robotics"} <= set(card.data.tags)
    assert card.data.datasets == ["my-lab/aloha-demo"]
    assert meta["encoder"]["random_init"] is True and meta["encoder"]["resolution"] == 32
    assert card.data.base_model is None and card.data.eval_results is None
    assert "No evaluation was run" in card.text and "training_config.json" in card.text
    for name in EXPORT_FILES[1:]:  # nothing of this machine in what is shared
        text = (out / name).read_text()
        assert str(tmp_path) not in text and str(run_dir) not in text, name
    res = runner.invoke(app, ["export", str(run_dir), "--out", str(tmp_path / "x"),
                              "--dataset", "not a repo"])  # fmt: skip
    assert res.exit_code == 2 and "not a Hub dataset id" in res.output


def test_the_encoder_is_the_cards_base_model_when_its_weights_are_metas():
    from vfjax.export import encoder_hub_id

    hub = "facebook/dinov3-vitl16-pretrain-lvd1689m"
    assert encoder_hub_id({"weights": "dinov3-vitl16-pretrain-lvd1689m"}) == hub
    assert encoder_hub_id({"weights": "dinov3_vitl16_pretrain_lvd1689m-8aa4cbdd.pth"}) == hub
    assert encoder_hub_id({"weights": "my-finetune.pth"}) is None
    assert encoder_hub_id({"weights": None, "random_init": True}) is None


def test_the_card_carries_vf_evals_metrics_as_model_index_results(run_dir, tmp_path):
    from dataclasses import fields

    from huggingface_hub import ModelCard, metadata_load

    from vfjax.evaluate import DetectionMetrics, MemberMetrics, ValueMetrics
    from vfjax.export import _DETECTION_FIGURES, _VALUE_FIGURES

    # The figures the card takes are named as vf eval's metrics.json names them.
    assert set(_VALUE_FIGURES) <= {f.name for f in fields(ValueMetrics)}
    assert set(_DETECTION_FIGURES) <= {f.name for f in fields(DetectionMetrics)}
    assert set(_VALUE_FIGURES) | {"auroc", "average_precision"} <= {
        f.name for f in fields(MemberMetrics)
    }
    member = lambda m, mse: {"member": m, "mse": mse, "mae": 0.2, "delta_v": 0.4,  # noqa: E731
                             "mean_v_success": 0.7, "mean_v_fail": 0.3, "rollout_mae": None,
                             "auroc": 0.8 + m / 100, "average_precision": 0.6}  # fmt: skip
    metrics = {
        "split_source": "the run's own validation episodes, never trained on",
        "store": "none", "episodes": {"evaluated": 12},
        "value": {"mse": 0.031, "mae": 0.12, "delta_v": 0.45},
        "detection": {"auroc": 0.91, "average_precision": 0.77, "tpr_at_threshold": 0.6,
                      "fpr_target": 0.05},
        "members": [member(0, 0.03), member(1, 0.04)],
        "alert": {"threshold": 0.37, "rule": "matched-fpr", "fpr": 0.05,
                  "conformal_threshold": 0.6, "sustain_samples": 2},
    }  # fmt: skip
    (run_dir / "eval").mkdir(exist_ok=True)
    (run_dir / "eval" / "metrics.json").write_text(json.dumps(metrics))
    try:
        _export(run_dir, tmp_path / "ens", "--ensemble", "--dataset", "my-lab/aloha-demo")
        _export(run_dir, tmp_path / "m1", "--member", "1")
    finally:
        (run_dir / "eval" / "metrics.json").unlink()
    card = ModelCard.load(tmp_path / "ens" / "README.md")
    got = {r.metric_type: r.metric_value for r in card.data.eval_results}
    assert got == {"mse": 0.031, "mae": 0.12, "delta_v": 0.45, "roc_auc": 0.91,
                   "average_precision": 0.77, "tpr_at_fpr": 0.6}  # fmt: skip
    assert {r.dataset_type for r in card.data.eval_results} == {"my-lab/aloha-demo"}
    index = metadata_load(tmp_path / "ens" / "README.md")["model-index"]
    assert index[0]["name"] == "vfjax-run" and len(index[0]["results"][0]["metrics"]) == 6
    assert "| p_fail AUROC (per frame) | 0.91 |" in card.text and "12 episodes" in card.text
    # One member of two: that member's own row of the run's metrics.
    card = ModelCard.load(tmp_path / "m1" / "README.md")
    got = {r.metric_type: r.metric_value for r in card.data.eval_results}
    assert got == {"mse": 0.04, "mae": 0.2, "delta_v": 0.4, "roc_auc": 0.81,
                   "average_precision": 0.6}  # fmt: skip
    assert {r.dataset_type for r in card.data.eval_results} == {"local"}  # no dataset id known


def _hub_cache(root, repo_id, export, commit="0123456789abcdef0123456789abcdef01234567"):
    """The layout huggingface_hub's downloads leave: blobs by sha256, a snapshot of relative
    symlinks to them per commit, refs/main naming the commit."""
    import hashlib

    repo = root / f"models--{repo_id.replace('/', '--')}"
    snapshot = repo / "snapshots" / commit
    (repo / "blobs").mkdir(parents=True)
    snapshot.mkdir(parents=True)
    for path in export.iterdir():
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        (repo / "blobs" / digest).write_bytes(path.read_bytes())
        (snapshot / path.name).symlink_to(f"../../blobs/{digest}")
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    return snapshot


def test_vf_serve_takes_a_repo_id_from_the_hub_cache_and_never_downloads(
    run_dir, tmp_path, monkeypatch
):
    from huggingface_hub import try_to_load_from_cache

    from vfjax.cli.hub import HubError, resolve_export
    from vfjax.formats.export import load_export_config

    _export(run_dir, tmp_path / "critic")
    cache = tmp_path / "hub"
    snapshot = _hub_cache(cache, "my-lab/critic", tmp_path / "critic")
    for name in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "HF_DATASETS_OFFLINE"):
        monkeypatch.setenv(name, "1")  # as vf serve sets them; restored afterwards
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    commit = snapshot.name
    for ref in ("my-lab/critic", "my-lab/critic@main", f"my-lab/critic@{commit}"):
        assert resolve_export(ref) == snapshot, ref
    cached = try_to_load_from_cache("my-lab/critic", "config.json", cache_dir=cache)
    assert Path(cached) == snapshot / "config.json"
    assert load_export_config(snapshot)["members"] == [0]
    want, _ = read_safetensors(tmp_path / "critic" / "model.safetensors")
    got, _ = read_safetensors(snapshot / "model.safetensors")
    assert all(np.array_equal(got[k], want[k]) for k in want)
    assert resolve_export(str(tmp_path / "critic")) == tmp_path / "critic"  # a directory wins
    with pytest.raises(HubError, match="at revision v2 is not in the Hugging Face cache"):
        resolve_export("my-lab/critic@v2")
    # Absent: one line naming the repo and the cache, before any torch is loaded.
    res = runner.invoke(app, ["serve", "my-lab/other"])
    assert res.exit_code == 2 and "Traceback" not in res.output
    assert "my-lab/other is not in the Hugging Face cache" in res.output
    assert f"the Hugging Face cache {cache} (vf serve never downloads" in res.output


def test_vf_push_refuses_an_incomplete_export_and_says_when_the_hub_is_unreachable(
    run_dir, tmp_path, monkeypatch
):
    import os
    import shutil

    out = tmp_path / "critic"
    _export(run_dir, out)
    partial = tmp_path / "partial"
    shutil.copytree(out, partial)
    (partial / "README.md").unlink()
    res = runner.invoke(app, ["push", str(partial), "my-lab/critic"])
    assert res.exit_code == 2 and "incomplete export, no README.md" in res.output
    res = runner.invoke(app, ["push", str(out), "not-a-repo-id"])
    assert res.exit_code == 2 and "not a Hub repo id" in res.output
    res = runner.invoke(app, ["push", str(out), "my-lab/critic--v2"])  # the Hub's own rule
    assert res.exit_code == 2 and "not a Hub repo id" in res.output
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.delenv("TRANSFORMERS_OFFLINE", raising=False)
    res = runner.invoke(app, ["push", str(out), "my-lab/critic"])
    assert res.exit_code == 2 and "HF_HUB_OFFLINE is set" in res.output
    monkeypatch.delenv("HF_HUB_OFFLINE")
    monkeypatch.setenv("TRANSFORMERS_OFFLINE", "1")  # huggingface_hub's other switch, CI's too
    res = runner.invoke(app, ["push", str(out), "my-lab/critic"])
    assert res.exit_code == 2 and "TRANSFORMERS_OFFLINE is set" in res.output
    # A Hub that does not answer: a port nothing listens on. In a fresh process, as a user
    # runs it, so that huggingface_hub reads the endpoint from the environment.
    port = free_port()
    # Neither offline switch, and no proxy between the client and the closed local port.
    drop = {"hf_hub_offline", "transformers_offline", "http_proxy", "https_proxy", "all_proxy"}
    env = {k: v for k, v in os.environ.items() if k.lower() not in drop}
    env["NO_PROXY"] = env["no_proxy"] = "127.0.0.1,localhost"
    env |= {"HF_ENDPOINT": f"http://127.0.0.1:{port}", "HF_TOKEN": "hf_not_a_real_token"}
    proc = subprocess.run(
        [sys.executable, "-m", "vfjax.cli", "push", str(out), "my-lab/critic"],
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.strip().splitlines() == [
        f"error: cannot reach the Hub at http://127.0.0.1:{port} (ConnectionError): check the "
        "network, or $HF_ENDPOINT; nothing was uploaded"
    ], proc.stderr


def test_the_cards_datasets_are_the_stores_datasets_in_lerobots_cache(tmp_path, monkeypatch):
    from vfjax.export import _hub_datasets

    home = tmp_path / "lerobot-home"
    monkeypatch.setenv("HF_LEROBOT_HOME", str(home))
    meta = {
        "sources": [
            {"root": str(home / "my-lab" / "aloha_hil")},  # LeRobotDataset("my-lab/aloha_hil")
            {"root": str(tmp_path / "local" / "ds")},  # a local dataset: no Hub id
            {"root": str(home / "my-lab" / "aloha_hil")},  # named once
        ]
    }
    assert _hub_datasets(meta, None) == ["my-lab/aloha_hil"]
    assert _hub_datasets(meta, ["org/given"]) == ["org/given"]  # --dataset wins
    with pytest.raises(ExportError, match="not a Hub dataset id"):
        _hub_datasets(meta, ["no-slash"])
