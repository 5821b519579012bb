"""Positions in the rows of (O, K) masks without sorting: blocks of 32 entries packed into
uint32 words and counted by popcounts (the active set's selection, `active`, and the search's
blocks, `search`)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp


def row_cumsum(m: jax.Array) -> jax.Array:
    """Inclusive int32 cumsum along the rows of an (O, K) mask or count array, as one flat 1-D
    cumsum (a batched cumsum is lowered to a slow reduce-window on CPU)."""
    O, K = m.shape
    c = jnp.cumsum(m.reshape(-1).astype(jnp.int32)).reshape(O, K)
    if O == 1:
        return c
    start = jnp.concatenate([jnp.zeros((1,), jnp.int32), c[:-1, -1]])
    return c - start[:, None]


def blocks(a: jax.Array, fill: Any) -> jax.Array:
    """An (O, K) array as (O, ⌈K/32⌉, 32) blocks of consecutive entries, padded with ``fill``."""
    O, K = a.shape
    nb = -(-K // 32)
    return jnp.pad(a, ((0, 0), (0, nb * 32 - K)), constant_values=fill).reshape(O, nb, 32)


def first_n_counted(mask: jax.Array, n: int) -> tuple[jax.Array, jax.Array]:
    """`first_n` and the number of set entries of each row, (O,) int32."""
    bits = jnp.uint32(1) << jnp.arange(32, dtype=jnp.uint32)
    # one word per block of 32 entries: a sum of distinct powers of two is their OR
    word = jnp.sum(jnp.where(blocks(mask, False), bits, jnp.uint32(0)), -1, dtype=jnp.uint32)
    nb = word.shape[1]
    total = jax.lax.population_count(word).astype(jnp.int32)
    upto = row_cumsum(total)  # (O, nb) count up to each block's end
    t = jnp.arange(1, n + 1, dtype=jnp.int32)
    blk = jnp.minimum(jnp.sum(upto[:, None, :] < t[None, :, None], -1, dtype=jnp.int32), nb - 1)
    r = t[None, :] - jnp.take_along_axis(upto - total, blk, 1)  # the r-th set bit of the word
    w = jnp.take_along_axis(word, blk, 1)
    pos = jnp.zeros_like(r)
    for width in (16, 8, 4, 2, 1):  # the bit lies in [pos, pos + 2 width)
        low = jax.lax.population_count(
            (w >> pos.astype(jnp.uint32)) & jnp.uint32((1 << width) - 1)).astype(jnp.int32)
        past = r > low
        r, pos = jnp.where(past, r - low, r), jnp.where(past, pos + width, pos)
    count = upto[:, -1]
    return jnp.where(t[None, :] <= count[:, None], blk * 32 + pos, -1), count


def first_n(mask: jax.Array, n: int) -> jax.Array:
    """The first ``n`` set entries of each row of an (O, K) mask, in order, as (O, n) int32
    (-1 after the last).

    Without a cumsum or a binary search over K (on CPU both cost more than the distances of
    all slots), and without a matrix product (a library call, or a scalar loop for integers):
    each row's blocks of 32 entries are packed into one uint32 word (one pass over the mask),
    a block's count is the word's popcount, the t-th entry lies in the first block whose
    running count reaches t, and its bit in the word is found by five popcounts of halving
    bit ranges. Elementwise work and plain reductions, no library call, so a small loop around
    it is still compiled as one function.
    """
    return first_n_counted(mask, n)[0]
