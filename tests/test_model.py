"""ValueFormer's architecture against Table I, and its causality."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vfjax.config import ModelConfig, get_config
from vfjax.model import ValueFormer, count_params, init_params, time_dim, time_features
from vfjax.windows import shared_windows, window_rows


def block_counts(params):
    top = {k: count_params(v) for k, v in params.items()}
    return {
        "vision": top["vision_proj"],
        "state": top["state_proj"],
        "time": top["time_proj"],
        "pos": top["pos_embed"],
        "transformer": sum(v for k, v in top.items() if k.startswith("layers_")),
        "final_norm": top["final_norm"],
        "mc_head": top["mc_head"],
        "bin_head": top["bin_head"],
    }


def test_the_tests_run_with_rank_promotion_an_error():
    # conftest.py sets it for the whole run: an implicit broadcast across ranks in the model,
    # the labels or the training program fails its test instead of passing silently.
    assert jax.config.jax_numpy_rank_promotion == "raise"
    with pytest.raises(ValueError, match="rank_promotion"):
        jnp.ones((2, 3)) + jnp.ones(3)


def test_parameter_count_matches_table_1_block_by_block():
    cfg = get_config("paper-main").model
    params = jax.eval_shape(lambda k: init_params(cfg, k), jax.random.key(0))
    assert block_counts(params) == {
        "vision": 1_573_120,
        "state": 3_840,
        "time": 768,
        "pos": 4_096,
        "transformer": 1_579_520,
        "final_norm": 512,
        "mc_head": 264_705,
        "bin_head": 33_025,
    }
    assert count_params(params) == 3_459_586


def tiny():
    return get_config("tiny").model


def inputs(cfg, key, batch=3):
    k1, k2, k3 = jax.random.split(key, 3)
    S = cfg.seq_len
    return (
        jax.random.normal(k1, (batch, S, cfg.n_views * cfg.view_dim)),
        jax.random.normal(k2, (batch, S, cfg.state_dim)),
        jax.random.uniform(k3, (batch, S, time_dim(cfg))),
    )


def test_causality_through_gradients():
    cfg = tiny()
    model = ValueFormer(cfg)
    params = init_params(cfg, jax.random.key(0))
    feats, state, tfeat = inputs(cfg, jax.random.key(1), batch=1)
    S = cfg.seq_len

    def outputs(feats):  # [S]: both heads at every position
        v_mc, v_bin = model.apply({"params": params}, feats, state, tfeat, all_positions=True)
        return (v_mc + v_bin)[0]

    jac = jax.jit(jax.jacrev(outputs))(feats)[:, 0]  # [S out, S in, F]
    dependence = np.asarray(jnp.abs(jac).sum(axis=-1))  # [S out, S in]
    future = np.triu(np.ones((S, S), bool), k=1)
    assert np.all(dependence[future] == 0.0), "a position sees a later frame"
    assert np.all(dependence[~future] > 0.0), "a position ignores an earlier frame"


def test_changing_a_later_frame_never_changes_an_earlier_output():
    cfg = tiny()
    model = ValueFormer(cfg)
    params = init_params(cfg, jax.random.key(0))
    feats, state, tfeat = inputs(cfg, jax.random.key(1))
    apply = jax.jit(lambda f, s: model.apply({"params": params}, f, s, tfeat, all_positions=True))
    base_mc, base_bin = apply(feats, state)
    t = cfg.seq_len // 2
    mc, b = apply(feats.at[:, t:].add(5.0), state.at[:, t:].add(5.0))
    np.testing.assert_array_equal(mc[:, :t], base_mc[:, :t])
    np.testing.assert_array_equal(b[:, :t], base_bin[:, :t])
    assert not np.allclose(mc[:, t:], base_mc[:, t:])
    # The last-token output (what training and serving read) is the last position's.
    last_mc, _ = model.apply({"params": params}, feats, state, tfeat)
    np.testing.assert_allclose(last_mc, base_mc[:, -1], rtol=1e-5, atol=1e-6)


def test_dropout_only_in_training_and_shapes():
    cfg = tiny()
    model = ValueFormer(cfg)
    params = init_params(cfg, jax.random.key(0))
    x = inputs(cfg, jax.random.key(2), batch=4)
    a = model.apply({"params": params}, *x)
    b = model.apply({"params": params}, *x)
    assert a[0].shape == (4,) and a[1].shape == (4,)
    np.testing.assert_array_equal(a[0], b[0])
    r = model.apply({"params": params}, *x, train=True, rngs={"dropout": jax.random.key(3)})
    assert not np.allclose(r[0], a[0])


def test_bad_feature_width_is_named():
    cfg = tiny()
    params = init_params(cfg, jax.random.key(0))
    feats, state, tfeat = inputs(cfg, jax.random.key(1))
    with pytest.raises(ValueError, match="2 views x 32"):
        ValueFormer(cfg).apply({"params": params}, feats[..., :10], state, tfeat)


def test_window_is_left_padded_with_the_first_frame():
    rows = window_rows(jnp.array([10, 12, 30]), jnp.array([10, 10, 20]), 4)
    np.testing.assert_array_equal(rows, [[10, 10, 10, 10], [10, 10, 11, 12], [27, 28, 29, 30]])


def test_time_feature_variants():
    t = jnp.array([0.0, 5.0, 10.0])
    paper = time_features(t, 20.0, ModelConfig())
    np.testing.assert_allclose(paper, [[0, 0], [5, 0.25], [10, 0.5]])
    horizon = time_features(t, 20.0, ModelConfig(time_features="horizon", nominal_horizon_s=40.0))
    np.testing.assert_allclose(horizon[:, 1], [0, 0.125, 0.25])
    assert time_features(t, 20.0, ModelConfig(time_features="seconds")).shape == (3, 1)


def test_bf16_matmuls_stay_close_to_float32_with_float32_gradients():
    cfg = tiny()
    bf = ModelConfig(**{**cfg.__dict__, "matmul": "bfloat16"})
    params = init_params(cfg, jax.random.key(0))
    x = inputs(cfg, jax.random.key(4), batch=8)

    def loss(params, c):
        v_mc, v_bin = ValueFormer(c).apply({"params": params}, *x)
        return jnp.mean(v_mc**2 + v_bin**2)

    # jitted, as training runs it (op by op, the model is hundreds of dispatches)
    l32, g32 = jax.jit(jax.value_and_grad(lambda p: loss(p, cfg)))(params)
    l16, g16 = jax.jit(jax.value_and_grad(lambda p: loss(p, bf)))(params)
    assert float(l16) == pytest.approx(float(l32), rel=0.05)
    for a, b in zip(jax.tree.leaves(g32), jax.tree.leaves(g16), strict=True):
        assert b.dtype == jnp.float32
        np.testing.assert_allclose(b, a, rtol=0.1, atol=0.05 * float(jnp.abs(a).max()) + 1e-6)


def test_byte_dropout_rounds_the_rate_to_k_over_256_and_keeps_the_mean():
    from vfjax.ops import byte_dropout

    x = jnp.ones((64, 1000), jnp.float32)
    key = jax.random.key(3)
    y = byte_dropout(key, x, 0.2)
    dropped = float(jnp.mean(y == 0))
    # 0.2 -> 51 / 256; kept values scaled by 256 / 205, so the mean stays 1.
    assert dropped == pytest.approx(51 / 256, abs=0.005)
    np.testing.assert_allclose(np.unique(np.asarray(y)), [0.0, 256 / 205], rtol=1e-6)
    assert float(y.mean()) == pytest.approx(1.0, abs=0.01)
    assert float(jnp.mean(byte_dropout(key, x, 0.4) == 0)) == pytest.approx(102 / 256, abs=0.005)
    np.testing.assert_array_equal(byte_dropout(key, x, 0.2), y)  # a function of the key
    assert not np.array_equal(byte_dropout(jax.random.key(4), x, 0.2), y)
    np.testing.assert_array_equal(byte_dropout(key, x, 0.001), x)  # rounds to no dropout
    # Odd sizes: the last word's spare bytes are dropped, every element gets a decision.
    assert byte_dropout(key, jnp.ones((3, 5)), 0.5).shape == (3, 5)
    # Under vmap each key gives the mask it gives alone (what a sweep's members rely on).
    keys = jax.random.split(key, 3)
    batched = jax.vmap(lambda k: byte_dropout(k, x, 0.2))(keys)
    for i in range(3):
        np.testing.assert_array_equal(batched[i], byte_dropout(keys[i], x, 0.2))


@pytest.mark.parametrize("matmul", ["float32", "bfloat16"])
def test_last_layer_for_the_last_token_alone_equals_the_full_layer(matmul):
    # Training and evaluation run the last layer for the last position only (its heads read
    # nothing else); the result must be the full layer's last position.
    cfg = dataclasses.replace(tiny(), matmul=matmul, n_layers=2)
    model = ValueFormer(cfg)
    params = init_params(cfg, jax.random.key(0))
    x = inputs(cfg, jax.random.key(1), batch=4)
    v_mc, v_bin = model.apply({"params": params}, *x)
    all_mc, all_bin = model.apply({"params": params}, *x, all_positions=True)
    np.testing.assert_allclose(v_mc, all_mc[:, -1], atol=2e-5)
    np.testing.assert_allclose(v_bin, all_bin[:, -1], atol=2e-5)


def test_shared_windows_equal_the_windows_they_stand_for():
    # Episodes of 3, 5, 40, 16 and 1 samples: shorter than the window, than the draw, and
    # longer than both, so ends wrap once, several times or not at all.
    lens = [3, 5, 40, 16, 1]
    starts = np.cumsum([0, *lens[:-1]])
    first = np.repeat(starts, lens)
    last = first + np.repeat(lens, lens) - 1
    rows = jnp.arange(len(first))
    for S, K in [(16, 16), (4, 8), (16, 4), (1, 3), (5, 1)]:
        frames, index, ends = shared_windows(rows, jnp.asarray(first), jnp.asarray(last), S, K)
        assert frames.shape == (len(first) * (S + K - 1),) and index.shape == (len(first) * K, S)
        np.testing.assert_array_equal(frames[index], window_rows(ends, jnp.asarray(first)[ends], S))
        ends = np.asarray(ends).reshape(-1, K)
        # The K windows of a draw are consecutive ends of the draw's own episode...
        assert np.all(first[ends] == first[:, None])
        np.testing.assert_array_equal(ends[:, 0], rows)
        # ...and with one draw per row every end of an episode is covered equally often.
        counts = np.bincount(ends.ravel(), minlength=len(first))
        for s, n in zip(starts, lens, strict=True):
            assert len(set(counts[s : s + n])) == 1, (S, K, counts[s : s + n])


def test_frame_index_input_equals_the_gathered_windows():
    cfg = tiny()
    model = ValueFormer(cfg)
    params = init_params(cfg, jax.random.key(0))
    S, K = cfg.seq_len, 3
    frames_all, state, tfeat = inputs(cfg, jax.random.key(2), batch=1)
    store = frames_all[0]  # one episode of S rows
    first, last = jnp.zeros(2, jnp.int32), jnp.full(2, S - 1, jnp.int32)
    frames, index, ends = shared_windows(jnp.array([2, S - 2]), first, last, S, K)
    win = window_rows(ends, first[:1].repeat(len(ends)), S)
    st, tf = state[0][win], tfeat[0][win]
    shared = model.apply({"params": params}, store[frames], st, tf, frame_index=index)
    plain = model.apply({"params": params}, store[win], st, tf)
    for a, b in zip(shared, plain, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("width_in, width_out", [(16, 4), (4, 16)])
def test_bf16_matmul_gradients_equal_the_rounded_float32_ones_also_under_vmap(width_in, width_out):
    # Both forms of the weight gradient (the narrower operand transposed: x^T g, or (g^T x)^T)
    # against float32 math on bf16-rounded inputs; member i of a vmap equals its own call.
    from vfjax.ops import bf16_matmul

    k1, k2 = jax.random.split(jax.random.key(0))
    x = jax.random.normal(k1, (3, 8, 5, width_in))
    w = jax.random.normal(k2, (3, width_in, width_out))
    bf = lambda a: a.astype(jnp.bfloat16).astype(jnp.float32)  # noqa: E731
    loss = lambda x, w: jnp.sum(jnp.sin(bf16_matmul(x, w)))  # noqa: E731
    ref = lambda x, w: jnp.sum(jnp.sin(bf(x) @ bf(w)))  # noqa: E731
    gx, gw = jax.vmap(jax.grad(loss, argnums=(0, 1)))(x, w)
    for i in range(3):
        rx, rw = jax.grad(ref, argnums=(0, 1))(x[i], w[i])
        np.testing.assert_allclose(gx[i], rx, rtol=0.02, atol=0.02 * float(jnp.abs(rx).max()))
        np.testing.assert_allclose(gw[i], rw, rtol=0.02, atol=0.02 * float(jnp.abs(rw).max()))
        one = jax.grad(loss, argnums=(0, 1))(x[i], w[i])
        np.testing.assert_allclose(one[1], gw[i], rtol=1e-6, atol=1e-6)
