"""The active set: the RFs an update or a prediction visits, chosen without sorting, and the
first free slot (docs/algorithm.md §8)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import kernels
from . import search as search_lib
from .params import LWPRConfig, LWPRParams
from .state import Search
from .store import RFStore, store_distances


def _row_cumsum(m: jax.Array) -> jax.Array:
    """Inclusive cumsum along the rows of an (O, K) mask, as one flat 1-D cumsum (a batched
    cumsum is lowered to a slow reduce-window on CPU)."""
    O, K = m.shape
    c = jnp.cumsum(m.reshape(-1).astype(jnp.int32)).reshape(O, K)
    if O == 1:
        return c
    start = jnp.concatenate([jnp.zeros((1,), jnp.int32), c[:-1, -1]])
    return c - start[:, None]


def first_n(mask: jax.Array, n: int) -> jax.Array:
    """The first ``n`` set entries of each row of an (O, K) mask, in order, as (O, n) int32
    (-1 after the last), by a binary search of the row's cumsum."""
    cs = _row_cumsum(mask)
    t = jnp.broadcast_to(jnp.arange(1, n + 1, dtype=jnp.int32), (mask.shape[0], n))
    pos = jax.vmap(lambda c, q: jnp.searchsorted(c, q, side="left", method="scan_unrolled"))(
        cs, t)
    return jnp.where(t <= cs[:, -1:], pos, -1).astype(jnp.int32)


def _first_argmax(w: jax.Array) -> jax.Array:
    """Index of the first maximum of each row of ``w`` (jnp.argmax without NaNs), as two plain
    reductions: a variadic (value, index) reduce is emitted as a slow scalar loop on CPU."""
    K = w.shape[1]
    m = jnp.max(w, axis=1, keepdims=True)
    ar = jnp.arange(K, dtype=jnp.int32)
    return jnp.min(jnp.where(w == m, ar[None, :], K), axis=1).astype(jnp.int32)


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


def select_active(
    w: jax.Array, size: int, thresh: jax.Array | float
) -> tuple[jax.Array, jax.Array]:
    """A static-size active set of each row of activations, without sorting (docs/algorithm.md §8).

    For each row of ``w`` (shape (O, K)) returns ``size`` distinct slot indices: the most and the
    second most active slot first, then the slots with w > ``thresh`` in index order, then
    filler slots (w ≤ ``thresh``). If more than ``size`` slots exceed ``thresh``, the ones with
    the highest indices are left out (the caller counts this as saturation).

    Args:
      w: (O, K) activations (no NaNs).
      size: static number of slots A ≤ K.
      thresh: activation threshold (0.001 in updates, the cutoff in predictions).

    Returns:
      (idx, n_above): (O, A) int32 indices and (O,) the number of slots with w > thresh.
    """
    O, K = w.shape
    ar = jnp.arange(K, dtype=jnp.int32)
    i_max = _first_argmax(w)
    is_max = ar[None, :] == i_max[:, None]
    i_sec = _first_argmax(jnp.where(is_max, -jnp.inf, w))
    is_sec = ar[None, :] == i_sec[:, None]
    top = is_max | is_sec
    above = w > thresh
    sel = above & ~top
    n_sel = jnp.sum(sel, axis=1, dtype=jnp.int32)
    cs_sel = _row_cumsum(sel)
    # the inclusive count of the other ("rest") slots follows without a second cumsum: slots
    # 0..k minus the selected and the top ones among them
    n_top = (ar[None, :] >= i_max[:, None]).astype(jnp.int32) + (
        ar[None, :] >= i_sec[:, None]
    ).astype(jnp.int32)
    cs_rest = ar[None, :] + 1 - cs_sel - n_top
    # the t-th "other" slot (t = 0 .. size-3): the (t+1)-th selected one if t < n_sel, else the
    # (t - n_sel + 1)-th remaining one; cumsums are non-decreasing, so a binary search finds it
    t = jnp.broadcast_to(jnp.arange(size - 2, dtype=jnp.int32), (O, size - 2))
    use_sel = t < n_sel[:, None]

    def search(cs: jax.Array, q: jax.Array) -> jax.Array:
        return jnp.searchsorted(cs, q, side="left", method="scan_unrolled").astype(jnp.int32)

    i_a = jax.vmap(search)(cs_sel, t + 1)
    i_b = jax.vmap(search)(cs_rest, t - n_sel[:, None] + 1)
    others = jnp.minimum(jnp.where(use_sel, i_a, i_b), K - 1)
    idx = jnp.concatenate([i_max[:, None], i_sec[:, None], others], axis=1)
    return idx, jnp.sum(above, axis=1, dtype=jnp.int32)


class ActiveSet(NamedTuple):
    """The active set of one update: A slots per output, gathered and written back by row."""

    slots: jax.Array  #: (n_out, A) int32 slot of each entry (-1: a filler, fewer candidates).
    read: jax.Array  #: (n_out·A,) store rows to gather (a filler reads its output's slot 0).
    write: jax.Array  #: (n_out·A,) store rows to scatter (a filler's is out of bounds).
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
    cache, of its candidates when they are exact at x̂ (`search.candidates`). The cache
    advances only where the sample is accepted (``ok``).
    """
    O, K, A = cfg.n_out, cfg.capacity, cfg.top_k
    base = (jnp.arange(O, dtype=jnp.int32) * K)[:, None]
    thr = -kernels.q_threshold(0.001, cfg.kernel)

    def select(q: jax.Array, slots: jax.Array | None = None):
        # on the distances (w is decreasing in q): the exponentials only for the active set
        score = jnp.where(jnp.isfinite(q), -q, -jnp.finfo(q.dtype).max)
        pos, n_above = select_active(score, A, thr)
        qs = jnp.take_along_axis(q, pos, 1)
        return (pos if slots is None else jnp.take_along_axis(slots, pos, 1)), qs, n_above

    if search is not None and q is None:
        new_search, cand = search_lib.candidates(cfg, params, store, search, x)
        idx, qs, n_above = jax.lax.cond(
            new_search.valid,
            lambda _: select(cand.q, cand.idx),
            lambda _: select(store_distances(cfg, store, x)),
            None,
        )
        search = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new_search, search)
        read = (jnp.maximum(idx, 0) + base).reshape(-1)
        write = jnp.where(idx.reshape(-1) >= 0, read, O * K + jnp.arange(O * A, dtype=jnp.int32))
        return ActiveSet(idx, read, write, qs, n_above), search
    if q is None:
        q = store_distances(cfg, store, x)
    idx, qs, n_above = select(q)
    rows = (idx + base).reshape(-1)
    return ActiveSet(idx, rows, rows, qs, n_above), search
