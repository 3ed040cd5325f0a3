"""Kernels tuned for XLA's CPU backend: bf16 matmuls on its fast path, byte dropout.

Exact replacements for `x @ w` (bf16 inputs, float32 accumulation) and for flax's dropout draw,
kept apart from the network (`vfjax.model`) so that the model reads as the paper's
architecture and the backend-specific forms are in one place (docs/benchmarks.md measures each).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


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


def transposed(a: jax.Array) -> jax.Array:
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
    gx = _bf16_dot(g, transposed(w.astype(bf)))
    x2 = x.reshape(-1, x.shape[-1]).astype(bf)
    g2 = g.reshape(-1, g.shape[-1]).astype(bf)
    # Transpose the narrower operand: x^T g, or (g^T x)^T with the final (small) transpose
    # kept out of the dot behind a barrier.
    if x2.shape[1] <= g2.shape[1]:
        gw = _bf16_dot(transposed(x2), g2)
    else:
        gw = jax.lax.optimization_barrier(_bf16_dot(transposed(g2), x2)).T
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
