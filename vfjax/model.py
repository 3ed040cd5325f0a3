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

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from vfjax.config import ModelConfig

# torch's LayerNorm epsilon (flax defaults to 1e-6): the exported twin must compute the same.
LayerNorm = functools.partial(nn.LayerNorm, epsilon=1e-5)


@jax.custom_vjp
def bf16_matmul(x: jax.Array, w: jax.Array) -> jax.Array:
    """`x @ w` with bfloat16 inputs and float32 accumulation, forward and backward.

    Plain `dtype=bfloat16` layers run bf16-in/bf16-out matmuls, which take a slow path on these
    CPUs; bf16-in/f32-out ones use the AMX units. The custom gradient keeps the backward matmuls
    on the same fast path (docs/benchmarks.md).
    """
    return _bf16_dot(x, w)


def _bf16_dot(x, w):
    bf = jnp.bfloat16
    return jnp.matmul(x.astype(bf), w.astype(bf), preferred_element_type=jnp.float32)


def _bf16_fwd(x, w):
    return _bf16_dot(x, w), (x, w)


def _transposed(a: jax.Array) -> jax.Array:
    """`a.T` of a 2-D array, materialised row-major on a CPU.

    XLA's CPU backend runs a bf16-in/f32-out dot on its fast path (YNNPACK, the AMX units) only
    when both operands are in canonical form; given `a.T` it folds the transpose into the dot's
    dimension numbers and then widens both operands to float32 instead (a weight gradient
    `x^T g` of the vision projection: 80-89 ms against 20 ms with this). An index gather is a
    transpose XLA does not fold; elsewhere the plain transpose is kept.
    """
    n, d = a.shape
    if jax.default_backend() != "cpu" or n * d >= 2**31:  # int32 indices (x64 is off)
        return a.T
    i = jax.lax.optimization_barrier(jnp.arange(n * d, dtype=jnp.int32))
    return a.reshape(-1)[(i % n) * d + i // n].reshape(d, n)


def _bf16_bwd(res, g):
    x, w = res
    bf = jnp.bfloat16
    gx = _bf16_dot(g, _transposed(w.astype(bf)))
    x2 = x.reshape(-1, x.shape[-1]).astype(bf)
    g2 = g.reshape(-1, g.shape[-1]).astype(bf)
    # Transpose the narrower operand: x^T g, or (g^T x)^T with the final (small) transpose
    # kept out of the dot behind a barrier.
    if x2.shape[1] <= g2.shape[1]:
        gw = _bf16_dot(_transposed(x2), g2)
    else:
        gw = jax.lax.optimization_barrier(_bf16_dot(_transposed(g2), x2)).T
    return gx.astype(x.dtype), gw.astype(w.dtype)


bf16_matmul.defvjp(_bf16_fwd, _bf16_bwd)


def byte_dropout(key: jax.Array, x: jax.Array, rate: float) -> jax.Array:
    """Inverted dropout whose decisions are bytes: four from each 32-bit threefry word.

    Flax's `nn.Dropout` draws one float32 uniform per element (one threefry call each), which
    at the paper's shapes is a sixth to a third of a training step on a CPU. Here one is dropped
    where its byte is below `round(rate * 256)`: the rate is rounded to k / 256 (0.2 -> 51 / 256
    = 0.1992, 0.4 -> 0.3984) and the kept values are scaled by the exact 1 / keep probability,
    so the expectation is unchanged. Threefry is counter-based, so under `vmap` each member's
    mask equals its single run's.
    """
    threshold = round(rate * 256)
    if threshold == 0:
        return x
    keep = 1.0 - threshold / 256.0
    n = x.size
    words = jax.random.bits(key, (-(-n // 4),), jnp.uint32)
    b = jax.lax.bitcast_convert_type(words, jnp.uint8).reshape(-1)[:n].reshape(x.shape)
    return jnp.where(b >= threshold, x / jnp.asarray(keep, x.dtype), jnp.zeros_like(x))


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
        return bf16_matmul(x, kernel) + bias


def dense(cfg: ModelConfig, features: int, name: str) -> nn.Module:
    if cfg.matmul == "bfloat16":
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


def window_rows(row: jax.Array, first_row: jax.Array, seq_len: int) -> jax.Array:
    """Store rows of the causal window ending at `row`, left-padded with the episode's first frame.

    `row` and `first_row` may carry any batch shape; the result adds a trailing `seq_len` axis.
    """
    offsets = jnp.arange(1 - seq_len, 1)
    return jnp.maximum(row[..., None] + offsets, first_row[..., None])


def shared_windows(
    row: jax.Array, first_row: jax.Array, last_row: jax.Array, seq_len: int, k: int
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The `k` consecutive windows ending at `row`..`row + k - 1` of each draw, and the frames
    they share.

    `row`, `first_row` and `last_row` are `[G]`. Window ends past the episode's last row wrap to
    its first rows (end `last + 1` is `first`, and so on, modulo the episode's length), so that
    with uniform draws every end of an episode is covered by the same number of them; windows
    are left-padded with the episode's first frame as in `window_rows`. Returns

    - `frames [G * (seq_len + k - 1)]`: store rows of each draw's shared frames;
    - `index [G * k, seq_len]`: for each window, its samples' positions in `frames`, so that
      `frames[index]` equals `window_rows(ends, first_row)` row for row;
    - `ends [G * k]`: each window's last row (where its labels are read).
    """
    S, M = seq_len, seq_len + k - 1
    r, first, last = row[:, None], first_row[:, None], last_row[:, None]
    n_ep = last - first + 1
    wrap = lambda v: first + (v - last - 1) % n_ep  # noqa: E731  (a virtual row past the end)
    v_end = r + jnp.arange(k)  # [G, k] virtual ends
    wrapped = v_end > last
    ends = jnp.where(wrapped, wrap(v_end), v_end)
    v = r - S + 1 + jnp.arange(M)  # [G, M] virtual rows of the shared frames
    frames = jnp.where(v > last, wrap(v), jnp.maximum(v, first))
    # Window j's sample o sits at virtual row v_end_j - S + 1 + o, block position j + o, except
    # where a wrapped window is left-padded: there it takes the block's last copy of the
    # episode's first frame at or before its end (virtual row last + 1 + c * n_ep).
    c = jnp.where(wrapped, (v_end - last - 1) // n_ep, 0)
    pad_at = jnp.where(wrapped, last + c * n_ep - r + S, 0)  # [G, k]
    pos = jnp.maximum(jnp.arange(k)[:, None] + jnp.arange(S), pad_at[..., None])  # [G, k, S]
    index = (jnp.arange(row.shape[0])[:, None, None] * M + pos).reshape(-1, S)
    return frames.reshape(-1), index, ends.reshape(-1)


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
        if self.cfg.matmul == "bfloat16":
            mm = bf16_matmul
        else:
            mm = jnp.matmul
        if not last_query_only:
            qkv = mm(x_BSD, w) + b
            return qkv[..., :D], qkv[..., D:]
        q = mm(x_BSD[:, -1:], w[:, :D]) + b[:D]
        return q, mm(x_BSD, w[:, D:]) + b[D:]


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
            logits_BHSS = jnp.where(causal_SS, logits_BHSS, jnp.finfo(logits_BHSS.dtype).min)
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
        x_BSD = x_BSD + pos_SD[:S]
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
