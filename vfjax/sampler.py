"""The grouped balanced sampler (paper: training objective section), on the device.

Each non-empty group of {expert-success, expert-fail, rollout-success, rollout-fail} gets the
same share of the sampling mass, spread uniformly over its training rows; empty groups drop out.
Takeover rows are then capped at `takeover_share` of the mass (the paper: about 20 %), the rest
rescaled to fill it (or, `train.takeover_share_of=hil-episodes`, the rows of every episode with
a takeover get exactly that share: `exact`); the training program passes the takeover flag only where the labels use
takeovers (`labels.use_takeovers`), so elsewhere the cap never applies. Drawing a batch is a pure function of a key: a binary search of uniforms in
the cumulative distribution, so a step samples with no host round trip.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vfjax.data import GROUPS


def row_probabilities(
    group: jax.Array,
    is_train: jax.Array,
    takeover: jax.Array,
    takeover_share: jax.Array,
    *,
    exact: bool = False,
) -> jax.Array:
    """Sampling probability of every row `[n]` (0 off the training set); sums to 1.

    The `takeover` rows' mass is capped at `takeover_share` (`exact`: set to it, up or down,
    where both kinds of row are present)."""
    onehot = (group[:, None] == jnp.arange(len(GROUPS))[None]) & is_train[:, None]  # [n, G]
    counts = onehot.sum(axis=0)
    share = jnp.where(counts > 0, 1.0 / jnp.maximum((counts > 0).sum(), 1), 0.0)
    p = (onehot * (share / jnp.maximum(counts, 1))[None]).sum(axis=1)
    # Cap the takeover rows' mass; below the cap it is left as the groups make it.
    mass = jnp.sum(jnp.where(takeover, p, 0.0))
    capped = takeover_share if exact else jnp.minimum(mass, takeover_share)
    scale_to = jnp.where(mass > 0, capped / jnp.maximum(mass, 1e-12), 1.0)
    scale_rest = jnp.where(mass < 1, (1 - capped) / jnp.maximum(1 - mass, 1e-12), 1.0)
    scaled = p * jnp.where(takeover, scale_to, scale_rest)
    # A share of 0 with nothing but takeover rows would leave no mass: keep the groups' then.
    p = jnp.where(jnp.sum(scaled) > 0, scaled, p)
    return p / jnp.sum(p)


def sample_rows(key: jax.Array, cdf: jax.Array, batch_size: int) -> jax.Array:
    """`batch_size` row indices drawn with replacement from the cumulative distribution `cdf`."""
    u = jax.random.uniform(key, (batch_size,), maxval=cdf[-1])
    return jnp.clip(jnp.searchsorted(cdf, u, side="right"), 0, cdf.shape[0] - 1)
