"""Causal windows over the feature store's rows: each sample with the `seq_len - 1` before it.

Rows are contiguous per episode; a window that would reach before the episode's first row is
left-padded with that first row (the paper's left padding at the start of an episode).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def window_rows(row: jax.Array, first_row: jax.Array, seq_len: int) -> jax.Array:
    """Store rows of the causal window ending at `row`, left-padded with the episode's first frame.

    `row` and `first_row` may carry any batch shape; the result adds a trailing `seq_len` axis.
    """
    offsets = jnp.arange(1 - seq_len, 1).reshape((1,) * row.ndim + (seq_len,))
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
    v_end = r + jnp.arange(k)[None]  # [G, k] virtual ends
    wrapped = v_end > last
    ends = jnp.where(wrapped, wrap(v_end), v_end)
    v = r - S + 1 + jnp.arange(M)[None]  # [G, M] virtual rows of the shared frames
    frames = jnp.where(v > last, wrap(v), jnp.maximum(v, first))
    # Window j's sample o sits at virtual row v_end_j - S + 1 + o, block position j + o, except
    # where a wrapped window is left-padded: there it takes the block's last copy of the
    # episode's first frame at or before its end (virtual row last + 1 + c * n_ep).
    c = jnp.where(wrapped, (v_end - last - 1) // n_ep, 0)
    pad_at = jnp.where(wrapped, last + c * n_ep - r + S, 0)  # [G, k]
    pos = jnp.maximum(
        jnp.arange(k)[None, :, None] + jnp.arange(S)[None, None], pad_at[..., None]
    )  # [G, k, S]
    index = (jnp.arange(row.shape[0])[:, None, None] * M + pos).reshape(-1, S)
    return frames.reshape(-1), index, ends.reshape(-1)
