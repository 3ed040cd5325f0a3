"""ValueFormer in Flax: the paper's architecture section and Table I.

One window of `seq_len` samples in, two logits out. Per frame the concatenated view CLS features,
the joint state and the time features are each projected to `d_model` and summed (Eq. mixer); a
learnable positional embedding is added; a causal pre-norm transformer encoder runs over the
window; the last token is LayerNorm'd and feeds the `V_mc` head (256-512-256-1, LayerNorm, GELU,
dropout) and the `V_bin` head (256-128-1, with dropout 0.4 on the path that feeds it).

Tensors are named by shape: B batch, S window, D d_model, F features, H heads, K head dim.
Parameter names follow PyTorch's nn.TransformerEncoderLayer (fused `in_proj` q/k/v, `out_proj`,
`linear1`, `linear2`, `norm1`, `norm2`) so that the export to the torch twin is one explicit map.
"""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from vfjax.config import ModelConfig
from vfjax.ops import bf16_matmul, byte_dropout, matmul_of

# torch's LayerNorm epsilon (flax defaults to 1e-6): the exported twin must compute the same.
LayerNorm = functools.partial(nn.LayerNorm, epsilon=1e-5)


class Dropout(nn.Module):
    """`nn.Dropout` with the draw chosen by `model.dropout_bits` (8: `byte_dropout`; 32: flax's)."""

    rate: float
    bits: int = 8

    @nn.compact
    def __call__(self, x: jax.Array, deterministic: bool) -> jax.Array:
        if self.bits == 32:
            return nn.Dropout(self.rate)(x, deterministic=deterministic)
        if deterministic or self.rate == 0.0:
            return x
        return byte_dropout(self.make_rng("dropout"), x, self.rate)


def dropout(cfg: ModelConfig, rate: float) -> Dropout:
    return Dropout(rate, cfg.dropout_bits)


class Bf16Dense(nn.Module):
    """`nn.Dense` for `model.matmul=bfloat16`: the same parameters (names, shapes, initialisers,
    float32) and `bf16_matmul`, without nn.Dense's promotion of the inputs to the kernel's
    float32. The vision projection's bfloat16 features (`data.features_for`) then go straight
    into the matmul instead of being widened to 100 MB of float32 and narrowed back, forward and
    backward."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features), jnp.float32
        )
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        y = bf16_matmul(x, kernel)
        return y + jnp.expand_dims(bias, tuple(range(y.ndim - 1)))


def inference_config(cfg: ModelConfig) -> ModelConfig:
    """The model as validation, prediction and evaluation run it: float32 matmuls, whatever it
    trained in (the parameters are float32 either way), so that every offline figure is the
    served float32 twin's."""
    return dataclasses.replace(cfg, matmul="float32")


def dense(cfg: ModelConfig, features: int, name: str) -> nn.Module:
    if matmul_of(cfg.matmul) == "bfloat16":
        return Bf16Dense(features, name=name)
    return nn.Dense(features, name=name)


def time_features(t_s: jax.Array, duration_s: jax.Array, cfg: ModelConfig) -> jax.Array:
    """The time features of samples at `t_s` seconds, `[..., time_dim(cfg)]`.

    "paper": (seconds, fraction of the episode), which needs the episode's length and so is not
    available to a live robot; "horizon": (seconds, seconds / nominal horizon), known online;
    "seconds": seconds only.
    """
    t_s = jnp.asarray(t_s, jnp.float32)
    if cfg.time_features == "seconds":
        return t_s[..., None]
    if cfg.time_features == "horizon":
        frac = t_s / cfg.nominal_horizon_s
    else:
        frac = t_s / jnp.maximum(jnp.asarray(duration_s, jnp.float32), 1e-6)
    return jnp.stack([t_s, frac], axis=-1)


def time_dim(cfg: ModelConfig) -> int:
    return 1 if cfg.time_features == "seconds" else 2


class QKVProj(nn.Module):
    """The fused q/k/v projection (`in_proj`, `[D, 3D]` as nn.Dense would hold it), able to
    project queries for the window's last position only while keys and values cover it all."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, x_BSD: jax.Array, last_query_only: bool):
        D = x_BSD.shape[-1]
        # The same parameters (names, shapes, initialisers) as nn.Dense(3 * D, name="in_proj").
        w = self.param("kernel", nn.initializers.lecun_normal(), (D, 3 * D), jnp.float32)
        b = self.param("bias", nn.initializers.zeros_init(), (3 * D,), jnp.float32)
        if matmul_of(self.cfg.matmul) == "bfloat16":
            mm = bf16_matmul
        else:
            mm = jnp.matmul
        if not last_query_only:
            qkv = mm(x_BSD, w) + b[None, None]
            return qkv[..., :D], qkv[..., D:]
        q = mm(x_BSD[:, -1:], w[:, :D]) + b[None, None, :D]
        return q, mm(x_BSD, w[:, D:]) + b[None, None, D:]


class CausalSelfAttention(nn.Module):
    """Causal multi-head self-attention. With `last_query_only` only the window's last position
    is a query (it sees every key, so no mask): what the last layer of a window whose heads read
    only the last token needs (of a 2-layer body's FLOPs, about two fifths fewer)."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, x_BSD: jax.Array, train: bool, last_query_only: bool = False) -> jax.Array:
        c = self.cfg
        B, S, D = x_BSD.shape
        H, K = c.n_heads, c.d_model // c.n_heads
        q, kv = QKVProj(c, name="in_proj")(x_BSD, last_query_only)
        Sq = q.shape[1]
        q_BSHK = q.reshape(B, Sq, H, K)
        kv = kv.reshape(B, S, 2, H, K)
        k_BSHK, v_BSHK = kv[:, :, 0], kv[:, :, 1]
        logits_BHSS = jnp.einsum("bshk,bthk->bhst", q_BSHK, k_BSHK) / jnp.sqrt(jnp.float32(K))
        if not last_query_only:
            causal_SS = jnp.tril(jnp.ones((S, S), bool))  # query s attends to keys t <= s only
            logits_BHSS = jnp.where(
                causal_SS[None, None], logits_BHSS, jnp.finfo(logits_BHSS.dtype).min
            )
        attn_BHSS = jax.nn.softmax(logits_BHSS, axis=-1)
        attn_BHSS = dropout(c, c.dropout)(attn_BHSS, deterministic=not train)
        out_BSHK = jnp.einsum("bhst,bthk->bshk", attn_BHSS, v_BSHK)
        return dense(c, D, "out_proj")(out_BSHK.reshape(B, Sq, D))


class EncoderLayer(nn.Module):
    """Pre-norm: x + drop(attn(norm1(x))), then x + drop(ffn(norm2(x))); GELU, FFN 4 x d_model.

    With `last_only` it returns the last position alone, `[B, 1, D]`, computed from keys and
    values over the whole window: equal to the last position of the full layer.
    """

    cfg: ModelConfig

    @nn.compact
    def __call__(self, x_BSD: jax.Array, train: bool, last_only: bool = False) -> jax.Array:
        c = self.cfg
        drop = lambda y: dropout(c, c.dropout)(y, deterministic=not train)  # noqa: E731
        h = CausalSelfAttention(c, name="self_attn")(
            LayerNorm(name="norm1")(x_BSD), train, last_query_only=last_only
        )
        if last_only:
            x_BSD = x_BSD[:, -1:]
        x_BSD = x_BSD + drop(h)
        h = dense(c, 4 * c.d_model, "linear1")(LayerNorm(name="norm2")(x_BSD))
        h = dense(c, c.d_model, "linear2")(drop(nn.gelu(h, approximate=False)))
        return x_BSD + drop(h)


class ValueHead(nn.Module):
    """`V_mc`: Linear-LayerNorm-GELU-Dropout twice, then Linear to one logit (256-512-256-1)."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, h: jax.Array, train: bool) -> jax.Array:
        for i, width in enumerate((512, 256)):
            h = dense(self.cfg, width, f"fc{i}")(h)
            h = nn.gelu(LayerNorm(name=f"norm{i}")(h), approximate=False)
            h = dropout(self.cfg, self.cfg.dropout)(h, deterministic=not train)
        return dense(self.cfg, 1, "out")(h)[..., 0]


class BinaryHead(nn.Module):
    """`V_bin`: 256-128-1 with GELU."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, h: jax.Array) -> jax.Array:
        h = nn.gelu(dense(self.cfg, 128, "fc0")(h), approximate=False)
        return dense(self.cfg, 1, "out")(h)[..., 0]


class ValueFormer(nn.Module):
    cfg: ModelConfig

    @nn.compact
    def __call__(
        self,
        features_BSF: jax.Array,
        state_BSQ: jax.Array,
        time_BST: jax.Array,
        train: bool = False,
        all_positions: bool = False,
        frame_index: jax.Array | None = None,
    ) -> tuple[jax.Array, jax.Array]:
        """(`V_mc` logit, `V_bin` logit), each `[B]` (or `[B, S]` with `all_positions`).

        `all_positions` applies the final norm and the heads to every position; position s then
        sees only samples 0..s of the window, which is how the causality test reads it.
        With `frame_index [B, S]`, `features` are `[N, F]` frames that windows share (see
        `shared_windows`): each is projected once and the windows read the projections; the
        same result as passing `features[frame_index]`.
        """
        c = self.cfg
        if features_BSF.shape[-1] != c.n_views * c.view_dim:
            raise ValueError(
                f"features have width {features_BSF.shape[-1]}, the model expects "
                f"{c.n_views} views x {c.view_dim} = {c.n_views * c.view_dim}"
            )
        S = state_BSQ.shape[1]
        if S > c.seq_len:
            raise ValueError(f"window of {S} samples is longer than seq_len {c.seq_len}")
        vision = dense(c, c.d_model, "vision_proj")(features_BSF)
        if frame_index is not None:
            vision = vision[frame_index]
        x_BSD = (
            vision
            + dense(c, c.d_model, "state_proj")(state_BSQ)
            + dense(c, c.d_model, "time_proj")(time_BST)
        )
        pos_SD = self.param("pos_embed", nn.initializers.normal(0.02), (c.seq_len, c.d_model))
        x_BSD = x_BSD + pos_SD[None, :S]
        for i in range(c.n_layers):
            # Only the last token reaches the heads, so the last layer computes that one alone.
            last_only = not all_positions and i == c.n_layers - 1
            x_BSD = EncoderLayer(c, name=f"layers_{i}")(x_BSD, train, last_only=last_only)
        h = x_BSD if all_positions else x_BSD[:, -1]
        h = LayerNorm(name="final_norm")(h)
        v_mc = ValueHead(c, name="mc_head")(h, train)
        h_bin = dropout(c, c.bin_dropout)(h, deterministic=not train)
        v_bin = BinaryHead(c, name="bin_head")(h_bin)
        return v_mc, v_bin


def seed_keys(seed) -> tuple[jax.Array, jax.Array]:
    """(init key, training key) of a member's seed: what the training program's `init` draws
    its parameters and its step keys from, and so what epoch 0 of a run is."""
    k_init, k_train = jax.random.split(jax.random.key(seed))
    return k_init, k_train


def init_params(cfg: ModelConfig, key: jax.Array):
    """Parameters of a fresh model (shape-first: nothing but the init runs)."""
    model = ValueFormer(cfg)
    S = cfg.seq_len
    dummy = (
        jnp.zeros((1, S, cfg.n_views * cfg.view_dim)),
        jnp.zeros((1, S, cfg.state_dim)),
        jnp.zeros((1, S, time_dim(cfg))),
    )
    return jax.jit(model.init)(key, *dummy)["params"]


def count_params(params) -> int:
    return sum(x.size for x in jax.tree.leaves(params))
