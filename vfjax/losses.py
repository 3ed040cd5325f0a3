"""The training objective (paper: Eq. bce_value and bce_cls)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def bce_with_logits(logit: jax.Array, target: jax.Array) -> jax.Array:
    """Per-element `-(y log s(l) + (1 - y) log(1 - s(l)))`, stable for large |l|."""
    return jax.nn.softplus(logit) - target * logit


def mc_loss(logit: jax.Array, v: jax.Array, weight: jax.Array, w_fail: jax.Array) -> jax.Array:
    """Eq. bce_value: `1/B sum_i w_i BCE(l_i, v_i)`, `w_i = weight_i (1 + (w_fail - 1) 1{v_i = 0})`.

    `weight` is the labels' per-frame regression weight (0.5 on takeover frames).
    """
    w = weight * (1.0 + (w_fail - 1.0) * (v == 0.0))
    return jnp.mean(w * bce_with_logits(logit, v))


def pos_weight(v_bin: jax.Array, mask: jax.Array, clip: tuple[float, float]) -> jax.Array:
    """`alpha_+ = clip(n_0 / n_1, lo, hi)` over the batch's unmasked frames (no gradient)."""
    n0 = jnp.sum(mask * (v_bin == 0.0))
    n1 = jnp.sum(mask * (v_bin == 1.0))
    return jax.lax.stop_gradient(jnp.clip(n0 / jnp.maximum(n1, 1.0), *clip))


def bin_loss(logit: jax.Array, v_bin: jax.Array, mask: jax.Array, clip=(0.1, 10.0)) -> jax.Array:
    """Eq. bce_cls: BCE with the good class (`v_bin = 1`) weighted by `alpha_+`, ignore-masked.

    As torch's `BCEWithLogitsLoss(pos_weight=alpha_+)`; the mean runs over unmasked frames.
    """
    alpha = pos_weight(v_bin, mask, clip)
    per = alpha * v_bin * jax.nn.softplus(-logit) + (1.0 - v_bin) * jax.nn.softplus(logit)
    return jnp.sum(mask * per) / jnp.maximum(jnp.sum(mask), 1.0)
