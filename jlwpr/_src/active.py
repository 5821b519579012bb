"""The active set: the RFs an update or a prediction visits, chosen without sorting, and the
first free slot (docs/algorithm.md §8)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import kernels, masks
from . import search as search_lib
from .config import LWPRConfig
from .params import LWPRParams
from .state import Search
from .store import RFStore, store_distances


def _first_two_argmax(w: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The first maximum i₁ of each row of an (O, K) array without NaNs, and the first maximum
    i₂ of the row with i₁ set to -inf (jnp.argmax twice), with one pass over the row.

    The pass takes the maximum of every block of 32 entries. The first block holding the
    row's maximum holds i₁; the second maximum is the larger of the other blocks' maxima and
    i₁'s block's maximum without i₁, and i₂ lies in the first block attaining it (i₁'s block
    counted without i₁). Inside a block the first position attaining a value is a
    32-wide reduction. The padding (-inf, after the last entry) never comes first: it is
    at most every entry, and of equal values the first wins.
    """
    s = masks.blocks(w, -jnp.inf)
    nb = s.shape[1]
    bmax = jnp.max(s, axis=2)  # (O, nb): the only pass over the row
    ab, a32 = jnp.arange(nb, dtype=jnp.int32), jnp.arange(32, dtype=jnp.int32)

    def first(mask: jax.Array, n: int, ar: jax.Array) -> jax.Array:
        return jnp.min(jnp.where(mask, ar, n), axis=1).astype(jnp.int32)

    def block(b: jax.Array) -> jax.Array:
        return jnp.take_along_axis(s, b[:, None, None], 1)[:, 0]  # (O, 32)

    m1 = jnp.max(bmax, axis=1, keepdims=True)
    b1 = first(bmax == m1, nb, ab)
    s1 = block(b1)
    p1 = first(s1 == m1, 32, a32)
    s1 = jnp.where(a32[None, :] == p1[:, None], -jnp.inf, s1)
    bmax2 = jnp.where(ab[None, :] == b1[:, None], jnp.max(s1, axis=1, keepdims=True), bmax)
    m2 = jnp.max(bmax2, axis=1, keepdims=True)
    b2 = first(bmax2 == m2, nb, ab)
    s2 = jnp.where((b2 == b1)[:, None], s1, block(b2))
    p2 = first(s2 == m2, 32, a32)
    return b1 * 32 + p1, b2 * 32 + p2


def first_free(active: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The first free slot of each row of an (O, K) live mask and whether there is one.

    One plain min-reduction (``jnp.argmax`` of a mask is a slower variadic reduce on CPU).

    Returns:
      (slot, has_free): (O,) int32 (K where the row is full) and (O,) bool.
    """
    K = active.shape[-1]
    ar = jnp.arange(K, dtype=jnp.int32)
    slot = jnp.min(jnp.where(active, K, ar), axis=-1).astype(jnp.int32)
    return slot, slot < K


def _drop_two(idx: jax.Array, a: jax.Array, b: jax.Array, n: int) -> jax.Array:
    """The first ``n`` entries of each row of ``idx`` (O, m) without the values a and b (O,)
    (each at most once in a row), in order."""
    O, m = idx.shape
    drop = (idx == a[:, None]) | (idx == b[:, None])
    ar = jnp.arange(m, dtype=jnp.int32)
    r1 = jnp.min(jnp.where(drop, ar, m), axis=1, keepdims=True)
    r2 = jnp.min(jnp.where(drop & (ar > r1), ar, m), axis=1, keepdims=True)
    pad = jnp.concatenate([idx, jnp.full((O, 2), -1, idx.dtype)], axis=1)
    j = ar[None, :n]
    shift = (j >= r1).astype(jnp.int32) + (j + 1 >= r2).astype(jnp.int32)
    return jnp.take_along_axis(pad, j + shift, 1)


def select_active(
    w: jax.Array, size: int, thresh: jax.Array | float
) -> tuple[jax.Array, jax.Array]:
    """A static-size active set of each row of activations, without sorting (docs/algorithm.md §8).

    For each row of ``w`` (shape (O, K), K ≥ 2) returns ``size`` entries: the most and the
    second most active slot first, then the other slots with w > ``thresh`` in index order
    (`masks.first_n`), then -1 (no slot). If more than ``size`` slots exceed ``thresh``, the ones
    with the highest indices are left out (the caller counts this as saturation).

    Two passes over the row: the block maxima of `_first_two_argmax` and the words of
    `masks.first_n`, which lists the first ``size`` slots above ``thresh``; the two most active are
    dropped from that list afterwards (its first ``size`` - 2 other entries are the first
    ``size`` - 2 slots above ``thresh`` other than those two, wherever the two lie).

    Args:
      w: (O, K) activations (no NaNs).
      size: static number of entries A ≥ 2.
      thresh: activation threshold (0.001 in updates, the cutoff in predictions).

    Returns:
      (idx, n_above): (O, A) int32 slots (-1: none) and (O,) the number of slots with
      w > thresh.
    """
    i_max, i_sec = _first_two_argmax(w)
    above, n_above = masks.first_n_counted(w > thresh, size)
    others = _drop_two(above, i_max, i_sec, size - 2)
    idx = jnp.concatenate([i_max[:, None], i_sec[:, None], others], axis=1)
    return idx, n_above


def take_entries(a: jax.Array, idx: jax.Array, fill: Any) -> jax.Array:
    """``a``'s entries at the (O, A) positions ``idx`` along its rows, ``fill`` where idx is -1."""
    return jnp.where(idx >= 0, jnp.take_along_axis(a, jnp.maximum(idx, 0), 1), fill)


class ActiveSet(NamedTuple):
    """The active set of one update: A slots per output, gathered and written back by row."""

    slots: jax.Array  #: (n_out, A) int32 slot of each entry (-1: none).
    read: jax.Array  #: (n_out·A,) store rows to gather (without a slot: its output's slot 0).
    write: jax.Array  #: (n_out·A,) store rows to scatter (without a slot: out of bounds).
    q: jax.Array  #: (n_out, A) distances at x̂ (+inf where empty).
    n_above: jax.Array  #: (n_out,) slots with w > 0.001 (more than A: saturated).


def find_active(
    cfg: LWPRConfig,
    params: LWPRParams,
    store: RFStore,
    x: jax.Array,
    ok: jax.Array,
    q: jax.Array | None,
    search: Search | None,
) -> tuple[ActiveSet, Search | None]:
    """The ``cfg.top_k`` slots of each output an update at x̂ visits (docs/algorithm.md §8).

    The two most active first, then those with w > 0.001 in slot order (`select_active`), on
    the distances of all slots (``q``, or one pass over the store) or, given a ``search``
    index, of its candidates when they are exact at x̂ (`search.candidates`). The index
    advances only where the sample is accepted (``ok``).
    """
    O, K, A = cfg.n_out, cfg.capacity, cfg.top_k
    thr = -kernels.q_threshold(0.001, cfg.kernel)

    def select(q: jax.Array, slots: jax.Array | None = None):
        # on the distances (w is decreasing in q): the exponentials only for the active set
        score = jnp.where(jnp.isfinite(q), -q, -jnp.finfo(q.dtype).max)
        pos, n_above = select_active(score, A, thr)
        qs = take_entries(q, pos, jnp.inf)
        return (pos if slots is None else take_entries(slots, pos, -1)), qs, n_above

    if search is not None and q is None:
        new_search, cand = search_lib.candidates(cfg, params, store, search, x)
        idx, qs, n_above = jax.lax.cond(
            cand.exact,
            lambda _: select(cand.q, cand.idx),
            lambda _: select(store_distances(cfg, store, x)),
            None,
        )
        search = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new_search, search)
    else:
        idx, qs, n_above = select(store_distances(cfg, store, x) if q is None else q)
    read = (jnp.maximum(idx, 0) + (jnp.arange(O, dtype=jnp.int32) * K)[:, None]).reshape(-1)
    write = jnp.where(idx.reshape(-1) >= 0, read, O * K + jnp.arange(O * A, dtype=jnp.int32))
    return ActiveSet(idx, read, write, qs, n_above), search
