"""Named configurations: the paper's defaults, validation, overrides."""

import dataclasses
import json

import numpy as np
import pytest

from vfjax import labels as L
from vfjax.config import (
    CONFIGS,
    ConfigError,
    LabelConfig,
    ModelConfig,
    TrainConfig,
    get_config,
    override,
)


def test_paper_main_holds_the_papers_defaults():
    cfg = get_config("paper-main")
    m, t, lab, d = cfg.model, cfg.train, cfg.labels, cfg.data
    assert (m.n_views, m.view_dim, m.state_dim) == (6, 1024, 14)
    assert (m.d_model, m.n_layers, m.n_heads, m.seq_len) == (256, 2, 4, 16)
    assert (m.dropout, m.bin_dropout) == (0.2, 0.4)
    assert (t.lr, t.weight_decay, t.warmup_epochs, t.batch_size) == (1e-4, 0.05, 5, 256)
    assert (t.max_epochs, t.patience, t.beta, t.pos_weight_clip) == (100, 15, 1.0, (0.1, 10.0))
    assert t.takeover_share == 0.2
    assert (lab.shape, lab.gamma, lab.rho, lab.vbin_route) == (
        "mc-smooth",
        0.99,
        0.25,
        "single-point",
    )
    assert (lab.lead_s, lab.ambiguous_s, lab.takeover_weight) == (1.5, 5.0, 0.5)
    assert d.stride_s == 0.5
    ablation = get_config("paper-label-ablation")
    assert (ablation.model.n_views, ablation.model.seq_len) == (4, 32)
    # Table III's legacy recipe: the episode-level auxiliary classifier at beta 0.1; the
    # dual-head form of the same comparison is a named configuration of its own.
    assert (ablation.labels.bin_target, ablation.train.beta) == ("episode", 0.1)
    dual = get_config("label-ablation-dual")
    assert (dual.labels.bin_target, dual.train.beta) == ("frames", 1.0)
    assert dual.model == ablation.model and get_config("paper-main").labels.bin_target == "frames"


def test_the_binary_only_ablation_is_v_bin_alone_on_the_segment_labels():
    # The paper's binary-only configuration: segment labels, V_bin only, no L_mc; its
    # checkpoints chosen by the V_bin head's validation loss. Everything else is paper-main's.
    cfg, main = get_config("paper-binary-only"), get_config("paper-main")
    assert cfg.labels.vbin_route == "intervals" and cfg.labels.bin_target == "frames"
    assert (cfg.train.mc_weight, cfg.train.select_on, cfg.train.beta) == (0.0, "val_loss_bin", 1.0)
    assert (main.train.mc_weight, main.train.select_on) == (1.0, "val_mse")
    assert cfg.model == main.model
    assert dataclasses.replace(cfg.labels, vbin_route="single-point") == main.labels
    assert dataclasses.replace(cfg.train, mc_weight=1.0, select_on="val_mse") == main.train


def test_a_run_from_before_the_recipe_settings_reads_as_it_trained():
    # config.json of a run written before labels.bin_target and train.takeover_share_of: the
    # per-frame head and the frame cap, what it trained with.
    from vfjax.config import config_from_dict

    d = get_config("paper-hil").to_dict()
    del d["labels"]["bin_target"], d["train"]["takeover_share_of"]
    del d["train"]["mc_weight"], d["train"]["select_on"]
    old = config_from_dict(d)
    assert (old.labels.bin_target, old.train.takeover_share_of) == ("frames", "takeover-frames")
    assert (old.train.mc_weight, old.train.select_on) == (1.0, "val_mse")
    assert old.labels.use_takeovers  # recorded in every config.json, so kept as it was


def test_every_registered_configuration_is_valid_and_serialises():
    for name, cfg in CONFIGS.items():
        assert cfg.name == name and cfg.description
        assert json.loads(cfg.to_json())["name"] == name


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: LabelConfig(gamma=1.0), "gamma must be in"),
        (lambda: LabelConfig(shape="clif"), "labels.shape"),
        (lambda: LabelConfig(lead_s=2.0, ambiguous_s=1.0), "ambiguous_s"),
        (lambda: LabelConfig(vbin_route="both"), "vbin_route"),
        (lambda: ModelConfig(d_model=250, n_heads=4), "divisible"),
        (lambda: ModelConfig(time_features="minutes"), "time_features"),
        (lambda: TrainConfig(select_on="val_mae"), "train.select_on"),
        (lambda: TrainConfig(mc_weight=-1.0), "train.mc_weight must be >= 0"),
        (lambda: TrainConfig(mc_weight=0.0, beta=0.0), "learn nothing"),
        # an untrained V_mc cannot choose the checkpoint
        (lambda: TrainConfig(mc_weight=0.0), "select_on=val_loss_bin"),
    ],
)
def test_invalid_settings_are_refused_with_the_field_named(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_configurations_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        get_config("paper-main").labels.gamma = 0.5


def test_unknown_names_get_a_did_you_mean():
    with pytest.raises(ValueError, match="did you mean 'paper-main'"):
        get_config("paper-mian")
    with pytest.raises(ValueError, match=r"did you mean labels\.gamma"):
        override(get_config("paper-main"), ["labels.gama=0.9"])


def test_overrides_parse_to_the_field_type_and_revalidate():
    cfg = override(
        get_config("paper-main"),
        [
            "labels.gamma=0.95",
            "model.seq_len=32",
            "labels.use_takeovers=false",
            "labels.shape=cliff",
        ],
    )
    assert (cfg.labels.gamma, cfg.model.seq_len, cfg.labels.use_takeovers) == (0.95, 32, False)
    assert get_config("paper-main").labels.gamma == 0.99  # the registry is untouched
    with pytest.raises(ValueError, match="'long' is not an integer"):
        override(cfg, ["model.seq_len=long"])
    with pytest.raises(ValueError, match="gamma must be in"):
        override(cfg, ["labels.gamma=1.5"])


def test_overrides_do_not_depend_on_their_order():
    # labels.ambiguous_s must stay >= labels.lead_s: each order of the two reaches the same config.
    pairs = ["labels.lead_s=6", "labels.ambiguous_s=8"]
    a = override(get_config("paper-main"), pairs)
    b = override(get_config("paper-main"), pairs[::-1])
    assert a == b and (a.labels.lead_s, a.labels.ambiguous_s) == (6.0, 8.0)
    assert override(a, ["train.lr=1e-3", "train.lr=2e-3"]).train.lr == 2e-3  # the last one wins


@pytest.mark.parametrize(
    "assignment, message",
    [
        ("train.pos_weight_clip=0.1", r"'0\.1' is not 2 numbers, e\.g\. 0\.1,10"),
        ("train.pos_weight_clip=0.1,nan", "is not 2 numbers"),
        ("train.seeed=1", r"train has no field 'seeed'; did you mean train\.seed\? \(fields: lr, "),
        ("trian.lr=1", r"no section 'trian' \(sections: labels, model, train, data\)"),
        ("train.lr", "is not of the form section.field=value"),
        ("labels.use_takeovers=maybe", "'maybe' is not true or false"),
        ("labels.lead_s=9", r"--set: labels.ambiguous_s \(5.0\) must be >= labels.lead_s \(9.0\)"),
    ],
)
def test_bad_overrides_say_what_a_value_must_be(assignment, message):
    with pytest.raises(ConfigError, match=message):
        override(get_config("paper-main"), [assignment])


def test_the_live_configuration_needs_no_episode_length():
    live, main = get_config("paper-live"), get_config("paper-main")
    assert live.model.time_features == "horizon" and main.model.time_features == "paper"
    assert dataclasses.replace(live.model, time_features="paper") == main.model
    assert (live.labels, live.train, live.data) == (main.labels, main.train, main.data)


def test_label_config_becomes_traced_parameters():
    p = L.LabelParams.from_config(LabelConfig(shape="c-late", vbin_route="intervals"))
    assert int(p.shape) == L.SHAPE_NAMES.index("c-late")
    assert bool(p.use_intervals) and not bool(p.use_takeovers)
    # Takeovers are the manual + intervention recipe's (paper-hil), not the default's.
    assert get_config("paper-hil").labels.use_takeovers
    assert not get_config("paper-main").labels.use_takeovers
    np.testing.assert_allclose(float(p.gamma), 0.99)
