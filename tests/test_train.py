"""The training stack end to end on a small corpus: it learns, checkpoints, resumes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from toy import toy_corpus

from vfjax import losses
from vfjax.config import get_config, override
from vfjax.data import GROUPS, build_train_data, describe_supervision
from vfjax.run import RunExistsError, fit, load_best_params, members_epoch, traced
from vfjax.sampler import row_probabilities, sample_rows
from vfjax.train import HParams, make_train, sampling_probabilities, stack_members

CFG = override(get_config("tiny"), ["train.max_epochs=8", "train.patience=8", "train.lr=0.001"])


@pytest.fixture(scope="module")
def toy():
    corpus, anns = toy_corpus()
    return build_train_data(corpus, anns, CFG, n_stages=4)


def members(*seeds):
    return stack_members([HParams.from_config(CFG, seed=s) for s in seeds])


# One epoch (20 steps of 32 windows) of the `tiny` configuration on the toy corpus, seed 0, on a
# CPU, as the code computed it when this test was written: a change to any number of the
# training program (labels, sampler, windows, model, dropout draws, loss, AdamW, schedule, keys,
# validation) shows here. Biases start at zero, so theirs are the training's alone. The labels
# use the toy corpus's takeovers (labels.use_takeovers, off by default), so that the takeover
# targets and the sampler's cap are pinned too.
GOLDEN_KEY = [928981903, 3453687069]  # the state's key data: split(key(0))[1]
GOLDEN_METRICS = {
    "loss": 0.8974248170852661,
    "loss_mc": 0.5573351979255676,
    "loss_bin": 0.3400895595550537,
    "val_mse": 0.017306117340922356,
    "val_loss_bin": 0.40686625242233276,
}
GOLDEN_PARAMS = {  # (path, flat index): value
    (("pos_embed",), 0): 0.020270192995667458,
    (("vision_proj", "kernel"), 0): -0.07708101719617844,
    (("layers_0", "self_attn", "in_proj", "kernel"), 0): -0.35196834802627563,
    (("layers_0", "linear2", "bias"), 0): 0.00026419683126732707,
    (("mc_head", "out", "bias"), 0): 0.0007843669154681265,
    (("bin_head", "out", "kernel"), 0): -0.07011492550373077,
}


def test_one_epoch_of_tiny_gives_the_golden_numbers():
    cfg = override(get_config("tiny"), ["labels.use_takeovers=true"])
    corpus, anns = toy_corpus()
    with jax.default_device(jax.devices("cpu")[0]):
        data, _ = build_train_data(corpus, anns, cfg, n_stages=4)
        trainer = make_train(cfg, data)
        hp = HParams.from_config(cfg)
        state = jax.jit(trainer.init)(hp)
        np.testing.assert_array_equal(state.key, GOLDEN_KEY)
        assert trainer.steps_per_epoch == 20
        state, metrics = jax.jit(trainer.epoch)(state, hp, data)
    assert int(state.step) == 20
    got = {k: float(metrics[k]) for k in GOLDEN_METRICS}
    np.testing.assert_allclose(list(got.values()), list(GOLDEN_METRICS.values()), rtol=1e-6)
    for (path, i), want in GOLDEN_PARAMS.items():
        leaf = state.params
        for name in path:
            leaf = leaf[name]
        assert float(np.asarray(leaf).reshape(-1)[i]) == pytest.approx(want, rel=1e-6), path


def test_split_is_by_episode_and_seeded(toy):
    _, split = toy
    assert not set(split.train) & set(split.val)
    assert len(split.val) == round(0.15 * 24)
    corpus, anns = toy_corpus()
    _, again = build_train_data(corpus, anns, CFG, n_stages=4)
    assert again == split
    _, named = build_train_data(corpus, anns, CFG, n_stages=4, val_episodes=[1, 2])
    assert named.val == (1, 2)


@pytest.mark.slow
def test_training_learns_checkpoints_and_keeps_the_best(toy, tmp_path):
    data, split = toy
    res = fit(CFG, data, split, members(0), tmp_path / "run", log=lambda s: None)
    hist = res.history
    assert res.epochs_run == 8 and len(hist) == 8
    assert hist[-1]["loss"] < hist[0]["loss"]
    assert res.best_val_mse[0] < hist[0]["val_mse"]
    assert res.best_val_mse[0] == min(h["val_mse"] for h in hist)
    assert (tmp_path / "run" / "history.csv").read_text().count("\n") == 9
    best = load_best_params(tmp_path / "run", CFG)
    trainer = make_train(CFG, data)
    hp = HParams.from_config(CFG, seed=0)
    one = jax.tree.map(lambda x: x[0], best)
    again = trainer.evaluate(one, hp, data)
    assert float(again["val_mse"]) == pytest.approx(res.best_val_mse[0], rel=1e-5)
    with pytest.raises(RunExistsError, match="--resume"):
        fit(CFG, data, split, members(0), tmp_path / "run", log=lambda s: None)


@pytest.mark.slow
def test_resume_reaches_the_same_result_as_an_uninterrupted_run(toy, tmp_path):
    data, split = toy
    cfg = override(CFG, ["train.max_epochs=4"])
    full = fit(cfg, data, split, members(3), tmp_path / "full", log=lambda s: None)
    fit(cfg, data, split, members(3), tmp_path / "cut", max_epochs=2, log=lambda s: None)
    lines = []
    resumed = fit(cfg, data, split, members(3), tmp_path / "cut", resume=True, log=lines.append)
    assert not any("warning" in line for line in lines)  # the same settings: nothing to say
    assert resumed.epochs_run == 4
    assert [h["val_mse"] for h in resumed.history] == [h["val_mse"] for h in full.history]
    a, b = load_best_params(tmp_path / "full", cfg), load_best_params(tmp_path / "cut", cfg)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)


def test_resuming_with_other_label_settings_says_which(toy, tmp_path):
    # A default that changed between the start and the resume (labels.use_takeovers, issue 20)
    # is named; more epochs or patience are not worth a word.
    data, split = toy
    fit(CFG, data, split, members(0), tmp_path / "r", max_epochs=1, log=lambda s: None)
    other = override(CFG, ["labels.use_takeovers=true", "train.max_epochs=9"])
    lines = []
    fit(other, data, split, members(0), tmp_path / "r", resume=True, max_epochs=2,
        log=lines.append)  # fmt: skip
    warned = [line for line in lines if line.startswith("warning: resumed with settings")]
    assert len(warned) == 1 and warned[0].endswith("labels.use_takeovers: False -> True")


BINARY_ONLY = [  # paper-binary-only's settings over `tiny`
    f"{k}={v}" for k, v in (("labels.vbin_route", "intervals"), ("train.mc_weight", 0),
                            ("train.select_on", "val_loss_bin"))
]  # fmt: skip


def test_the_binary_only_ablation_trains_v_bin_alone():
    # mc_weight=0: the loss is beta L_bin exactly and V_mc's head gets no gradient (without
    # weight decay its parameters stay as initialised); the rest of the model learns.
    cfg = override(CFG, [*BINARY_ONLY, "train.weight_decay=0"])
    corpus, anns = toy_corpus()
    data, _ = build_train_data(corpus, anns, cfg, n_stages=4)
    trainer = make_train(cfg, data)
    hp = HParams.from_config(cfg)
    state0 = jax.jit(trainer.init)(hp)
    state, metrics = jax.jit(trainer.epoch)(state0, hp, data)
    assert float(metrics["loss"]) == float(metrics["loss_bin"]) and float(metrics["loss_mc"]) > 0
    same = jax.tree.map(np.array_equal, state.params["mc_head"], state0.params["mc_head"])
    assert all(jax.tree.leaves(same))
    for part in ("bin_head", "vision_proj", "layers_0"):
        moved = jax.tree.map(np.array_equal, state.params[part], state0.params[part])
        assert not all(jax.tree.leaves(moved)), part
    line = describe_supervision(cfg, corpus, anns)
    assert line.startswith("supervision: V_mc not learnt (train.mc_weight=0")


@pytest.mark.slow
def test_checkpoints_are_kept_by_the_figure_select_on_names(tmp_path):
    from vfjax.formats.errors import VfError

    cfg = override(CFG, [*BINARY_ONLY, "train.max_epochs=4", "train.patience=4"])
    corpus, anns = toy_corpus()
    data, split = build_train_data(corpus, anns, cfg, n_stages=4)
    res = fit(cfg, data, split, members(0), tmp_path / "b", log=lambda s: None)
    hist = res.history
    losses_bin = [h["val_loss_bin"] for h in hist]
    k = int(np.argmin(losses_bin))
    assert res.select_on == "val_loss_bin" and res.best_epoch[0] == k + 1
    assert res.best_score[0] == pytest.approx(losses_bin[k], rel=1e-6)
    assert res.best_val_mse[0] == pytest.approx(hist[k]["val_mse"], rel=1e-6)  # at that epoch
    one = jax.tree.map(lambda x: x[0], load_best_params(tmp_path / "b", cfg))
    again = make_train(cfg, data).evaluate(one, HParams.from_config(cfg, seed=0), data)
    assert float(again["val_loss_bin"]) == pytest.approx(losses_bin[k], rel=1e-5)
    # its best so far is a V_bin loss: resuming it to keep checkpoints by V_mc's MSE is refused
    other = override(cfg, ["train.mc_weight=1", "train.select_on=val_mse"])
    with pytest.raises(VfError, match="another validation figure"):
        fit(other, data, split, members(0), tmp_path / "b", resume=True, log=lambda s: None)


@pytest.mark.slow
def test_a_label_shapes_checkpoint_can_be_kept_by_its_mse_on_the_mc_smooth_target(toy, tmp_path):
    """train.select_on=val_mse_mc_smooth (the label-shape ablation's selection, the paper's
    "best validation MSE on the original target"): V_mc's MSE against MC-smooth labels whatever
    the member's own shape; for an MC-smooth member it is its val_mse, for a cliff member the
    MSE of the same predictions against the MC-smooth labels."""
    from vfjax.config import shape_index
    from vfjax.data import row_labels

    data, split = toy
    cfg = override(CFG, ["train.select_on=val_mse_mc_smooth", "train.max_epochs=3"])
    cliff = HParams.from_config(cfg, seed=0, shape=shape_index("cliff"))
    res = fit(cfg, data, split, stack_members([cliff]), tmp_path / "c", log=lambda s: None)
    scores = [h["val_mse_mc_smooth"] for h in res.history]
    assert res.select_on == "val_mse_mc_smooth"
    assert res.best_score[0] == pytest.approx(min(scores), rel=1e-6)
    assert res.best_epoch[0] == int(np.argmin(scores)) + 1
    one = jax.tree.map(lambda x: x[0], load_best_params(tmp_path / "c", cfg))
    trainer = make_train(cfg, data)
    got = trainer.evaluate(one, cliff, data)
    smooth = HParams.from_config(cfg, seed=0)  # the same member with the MC-smooth shape
    same = trainer.evaluate(one, smooth, data)
    assert float(same["val_mse_mc_smooth"]) == pytest.approx(float(same["val_mse"]), rel=1e-6)
    assert float(got["val_mse_mc_smooth"]) == pytest.approx(float(same["val_mse"]), rel=1e-6)
    assert float(got["val_mse"]) != pytest.approx(float(got["val_mse_mc_smooth"]), rel=1e-3)
    ref = row_labels(data, smooth.labels).v_mc[data.val_rows][np.asarray(data.val_valid)]
    assert ref.shape[0] > 0  # the MC-smooth labels the figure is scored against


def test_the_trace_counter_counts_the_programs_jit_compiles():
    f, traces = traced(lambda x: 2 * x)
    f = jax.jit(f)
    f(jnp.float32(1.0)), f(jnp.float32(2.0))
    assert traces == [1]
    f(jnp.ones(3))  # a new shape: a second program
    assert traces == [2]


def test_no_retrace_after_the_first_epoch(toy):
    data, _ = toy
    trainer = make_train(CFG, data)
    epoch, traces = traced(members_epoch(trainer, "vmap"))
    epoch = jax.jit(epoch, donate_argnums=0)
    hp = members(0)
    state = jax.jit(jax.vmap(trainer.init))(hp)
    for _ in range(3):
        state, _ = epoch(state, hp, data)
    assert traces == [1]


def test_sampler_balances_groups_and_caps_takeovers():
    # 90 expert-success rows, 10 rollout-fail rows of which 5 are takeovers, 20 not training.
    group = jnp.array([0] * 90 + [3] * 10 + [2] * 20)
    is_train = jnp.arange(120) < 100
    takeover = (jnp.arange(120) >= 95) & (jnp.arange(120) < 100)
    p = row_probabilities(group, is_train, takeover, jnp.float32(1.0))
    np.testing.assert_allclose(
        [p[:90].sum(), p[90:100].sum(), p[100:].sum()], [0.5, 0.5, 0.0], atol=1e-6
    )
    p = row_probabilities(group, is_train, takeover, jnp.float32(0.1))  # 0.25 capped to 0.1
    np.testing.assert_allclose(p[95:100].sum(), 0.1, atol=1e-6)
    np.testing.assert_allclose(p.sum(), 1.0, atol=1e-6)
    np.testing.assert_allclose(
        p[:90].sum() / p[90:95].sum(), 2.0, rtol=1e-5
    )  # rest rescaled evenly
    rows = sample_rows(jax.random.key(0), jnp.cumsum(p), 20000)
    assert not np.any(np.asarray(rows) >= 100)
    np.testing.assert_allclose(np.mean(np.asarray(rows) >= 95), 0.1, atol=0.01)
    assert GROUPS[1] == "expert-fail"  # the empty group dropped out above


def test_takeover_frames_are_ordinary_frames_unless_the_labels_use_takeovers(toy):
    # A store with an intervention column, trained under the default (paper-main's) labels:
    # no takeover target, weight or dip, and the sampler's takeover cap does not apply.
    from vfjax.data import row_labels
    from vfjax.labels import LabelParams

    data, _ = toy
    flag = np.asarray(data.takeover)
    assert flag.any()  # the toy corpus has takeovers
    unflagged = data.replace(
        takeover=jnp.zeros_like(data.takeover),
        episodes=data.episodes.replace(takeover=jnp.zeros_like(data.episodes.takeover)),
    )
    for cfg, uses in ((CFG, False), (override(CFG, ["labels.use_takeovers=true"]), True)):
        lab = LabelParams.from_config(cfg.labels)
        a, b = row_labels(data, lab), row_labels(unflagged, lab)
        same = all(
            np.array_equal(np.asarray(x), np.asarray(y))
            for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True)
        )
        assert same != uses
        if not uses:
            assert np.all(np.asarray(a.weight)[np.asarray(a.valid)] == 1.0)
    corpus, anns = toy_corpus()
    n_flag = int(corpus.takeover.sum())
    n_eps = sum(
        bool(corpus.takeover[e.first_row : e.first_row + e.n_rows].any()) for e in corpus.episodes
    )
    said = describe_supervision(CFG, corpus, anns)
    assert f"takeovers not used: the data flags {n_flag} frames in {n_eps} episodes" in said
    said = describe_supervision(override(CFG, ["labels.use_takeovers=true"]), corpus, anns)
    assert f"takeovers used: {n_flag} flagged frames in {n_eps} episodes" in said
    free = row_probabilities(data.group, data.is_train, jnp.zeros_like(flag), jnp.float32(1.0))
    assert float(free[flag].sum()) > 0.02  # what the toy's takeover frames get uncapped
    for cfg, uses in ((CFG, False), (override(CFG, ["labels.use_takeovers=true"]), True)):
        p = sampling_probabilities(data, HParams.from_config(cfg, takeover_share=0.01))
        if uses:
            np.testing.assert_allclose(float(p[flag].sum()), 0.01, rtol=1e-4)  # capped
        else:
            np.testing.assert_allclose(np.asarray(p), np.asarray(free), rtol=1e-6)


def test_the_hil_episode_share_sets_the_takeover_episodes_mass(toy):
    # train.takeover_share_of=hil-episodes (paper-hil's): every row of an episode with a
    # takeover, flagged or not, together gets exactly takeover_share of the mass, up or down;
    # the frame cap of the default reading never binds on the toy's takeovers at 0.3.
    data, _ = toy
    first, flag = np.asarray(data.first_row), np.asarray(data.takeover)
    hil_rows = np.isin(first, first[flag])
    train = np.asarray(data.is_train)
    assert (hil_rows & ~flag & train).any()  # the episodes' unflagged rows count too
    on = override(CFG, ["labels.use_takeovers=true"])
    for share in (0.1, 0.3, 0.6):
        hp = HParams.from_config(on, takeover_share=share)
        p = np.asarray(sampling_probabilities(data, hp, "hil-episodes"))
        np.testing.assert_allclose(p[hil_rows].sum(), share, rtol=1e-4)
        np.testing.assert_allclose(p.sum(), 1.0, rtol=1e-5)
        assert np.all(p[~train] == 0)
    free = np.asarray(sampling_probabilities(data, HParams.from_config(on, takeover_share=1.0)))
    capped = np.asarray(sampling_probabilities(data, HParams.from_config(on, takeover_share=0.3)))
    np.testing.assert_allclose(capped, free, rtol=1e-6)  # the frame cap: 0.3 does not bind
    # Without takeover labels neither reading moves the sampler.
    off = HParams.from_config(CFG, takeover_share=0.3)
    np.testing.assert_allclose(
        np.asarray(sampling_probabilities(data, off, "hil-episodes")), free_of(data), rtol=1e-6
    )


def free_of(data):
    return np.asarray(
        row_probabilities(data.group, data.is_train, jnp.zeros_like(data.takeover), 1.0)
    )


def test_losses_match_hand_computed_values():
    logit, v = jnp.array([0.0, 2.0]), jnp.array([0.5, 0.0])
    want = [np.log(2), np.log1p(np.exp(2.0))]
    np.testing.assert_allclose(losses.bce_with_logits(logit, v), want, rtol=1e-6)
    w = jnp.array([1.0, 0.5])
    np.testing.assert_allclose(
        losses.mc_loss(logit, v, w, 3.0), (want[0] + 0.5 * 3 * want[1]) / 2, rtol=1e-6
    )
    # 3 good frames, 1 mistake, 1 ignored: alpha_+ = clip(1/3) = 1/3 on the good terms.
    lb, vb = jnp.array([1.0, 1.0, 1.0, -1.0, 5.0]), jnp.array([1.0, 1.0, 1.0, 0.0, 0.0])
    mask = jnp.array([1.0, 1.0, 1.0, 1.0, 0.0])
    sp = np.log1p(np.exp(-1.0))
    np.testing.assert_allclose(losses.bin_loss(lb, vb, mask), (3 * sp / 3 + sp) / 4, rtol=1e-6)
    assert float(losses.pos_weight(jnp.ones(100), jnp.ones(100), (0.1, 10.0))) == pytest.approx(0.1)


def test_float16_features_stay_float16_on_the_device_and_widen_exactly():
    import dataclasses

    from vfjax.data import features_for

    corpus, anns = toy_corpus()
    cfg = CFG
    half = dataclasses.replace(corpus, features=corpus.features.astype(np.float16))
    wide = dataclasses.replace(half, features=half.features.astype(np.float32))
    d16, _ = build_train_data(half, anns, cfg, n_stages=4)
    d32, _ = build_train_data(wide, anns, cfg, n_stages=4)
    assert d16.features.dtype == jnp.float16 and d32.features.dtype == jnp.float32
    rows = jnp.arange(len(corpus.features))
    np.testing.assert_array_equal(features_for(d16.features[rows], cfg.model), d32.features[rows])
    bf = dataclasses.replace(cfg.model, matmul="bfloat16")
    assert features_for(d16.features[rows], bf).dtype == jnp.bfloat16


def test_windows_sharing_frames_are_the_windows_of_their_label_rows(toy):
    # train.windows_per_draw=K: the batch's shared frames, read through the frame index, are
    # exactly the windows ending at the rows whose labels the loss reads.
    from vfjax.data import features_for
    from vfjax.windows import window_rows

    data, _ = toy
    S = CFG.model.seq_len
    cfg = override(CFG, ["train.windows_per_draw=4"])
    trainer = make_train(cfg, data)
    p = row_probabilities(data.group, data.is_train, data.takeover, jnp.float32(0.2))
    (feats, index, state, tfeat), rows = trainer.sample_batch(
        data, jnp.cumsum(p), jax.random.key(3)
    )
    B = cfg.train.batch_size
    assert rows.shape == (B,) and index.shape == (B, S)
    assert feats.shape[0] == B // 4 * (S + 3)
    assert bool(jnp.all(data.is_train[rows]))
    win = window_rows(rows, data.first_row[rows], S)
    np.testing.assert_array_equal(feats[index], features_for(data.features[win], cfg.model))
    np.testing.assert_array_equal(state, data.state[win])
    np.testing.assert_array_equal(tfeat, data.time[win])
    # Four consecutive ends of one episode per draw (wrapping to its start past its end).
    ends = np.asarray(rows).reshape(-1, 4)
    first, last = np.asarray(data.first_row)[ends], np.asarray(data.last_row)[ends]
    assert np.all(first == first[:, :1])
    n_ep = last - first + 1
    np.testing.assert_array_equal(
        (ends - first) % n_ep, (ends[:, :1] - first + np.arange(4)) % n_ep
    )
    with pytest.raises(ValueError, match=r"multiple of train\.windows_per_draw"):
        override(CFG, ["train.windows_per_draw=3"])


def test_a_store_smaller_than_a_batch_is_projected_once_per_step_to_the_same_training(toy):
    # With fewer store rows than a batch has window samples (B x S), a step projects every row
    # once and the windows read the projections: the same windows, labels and dropout draws as
    # gathering the windows' features, so an epoch ends at the same parameters up to rounding.
    from vfjax.data import features_for
    from vfjax.windows import window_rows

    data, _ = toy
    n, B, S = data.features.shape[0], CFG.train.batch_size, CFG.model.seq_len
    assert n > B * S  # the toy store: gathered windows by default, as every other toy test
    assert not make_train(CFG, data).projects_store
    small = override(CFG, ["train.batch_size=128"])  # 128 x 8 = 1024 samples > n rows
    assert 128 * S > n and make_train(small, data).projects_store
    once = make_train(CFG, data, project_store=True)
    gathered = make_train(CFG, data, project_store=False)
    assert once.projects_store and not gathered.projects_store
    assert once.steps_per_epoch == gathered.steps_per_epoch == 20
    cdf = jnp.cumsum(row_probabilities(data.group, data.is_train, data.takeover, jnp.float32(0.2)))
    (feats, index, state, tfeat), rows = once.sample_batch(data, cdf, jax.random.key(5))
    (feats_g, none, state_g, tfeat_g), rows_g = gathered.sample_batch(data, cdf, jax.random.key(5))
    assert none is None and feats.shape[0] == n and index.shape == (B, S)
    np.testing.assert_array_equal(rows, rows_g)
    np.testing.assert_array_equal(index, window_rows(rows, data.first_row[rows], S))
    np.testing.assert_array_equal(feats[index], feats_g)
    np.testing.assert_array_equal(feats, features_for(data.features, CFG.model))
    np.testing.assert_array_equal(state, state_g)
    np.testing.assert_array_equal(tfeat, tfeat_g)
    hp = HParams.from_config(CFG)
    out = {}
    for name, trainer in (("once", once), ("gathered", gathered)):
        st = jax.jit(trainer.init)(hp)
        epoch = jax.jit(trainer.epoch)
        for _ in range(2):
            st, metrics = epoch(st, hp, data)
        out[name] = (st, metrics)
    (st_o, m_o), (st_g, m_g) = out["once"], out["gathered"]
    for k in ("loss", "loss_mc", "loss_bin", "val_mse", "val_loss_bin"):
        np.testing.assert_allclose(float(m_o[k]), float(m_g[k]), rtol=2e-5, err_msg=k)
    # AdamW normalises each gradient, so rounding in a near-zero one moves its parameter by
    # up to a step's size: the parameters agree leaf by leaf in norm, not element by element.
    for a, b in zip(jax.tree.leaves(st_o.params), jax.tree.leaves(st_g.params), strict=True):
        assert np.linalg.norm(a - b) <= 1e-2 * np.linalg.norm(b)


def test_an_epoch_with_windows_sharing_frames_trains_alike_mapped_and_vmapped(toy):
    data, _ = toy
    cfg = override(CFG, ["train.windows_per_draw=4"])
    trainer = make_train(cfg, data)
    hp = stack_members([HParams.from_config(cfg, seed=s) for s in (0, 1)])
    out = {}
    for strategy in ("map", "vmap"):
        epoch = jax.jit(members_epoch(trainer, strategy))
        state, first = epoch(jax.jit(jax.vmap(trainer.init))(hp), hp, data)
        for _ in range(2):
            state, last = epoch(state, hp, data)
        out[strategy] = (first, last)
    first, last = out["map"]
    assert np.all(np.isfinite(last["loss"])) and np.all(last["loss"] < first["loss"])
    np.testing.assert_allclose(out["vmap"][1]["val_mse"], last["val_mse"], rtol=1e-4)
