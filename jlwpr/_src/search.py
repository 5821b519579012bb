"""Finding the RFs a query activates without reading every slot (``docs/growth.md``, Search).

An RF's distance d(x) = sqrt(q(x)) = ‖M(x − c)‖ is a norm of x − c, so by the triangle
inequality |d(x') − d(x)| ≤ ‖M(x' − x)‖ ≤ L ‖x' − x‖₂, with L = sqrt(max_n D_nn) for a
diagonal metric and L = ‖D‖_F^{1/2} ≥ ‖M‖₂ for a full one. Its activation exceeds a threshold
t (w > t ⇔ d < d_t) somewhere within ‖x' − x_r‖ < ρ only if r = (d(x_r) − d_t) / L < ρ.

At a refresh point x_r the C slots of smallest r of each output are its candidates, and ρ is
the smallest r of the others (over all outputs). While the queries stay within ρ of x_r, every
RF outside the candidates has w ≤ t, so a pass over the candidates finds exactly what a pass
over all slots finds. An RF created since the refresh is added to its output's candidates.
Smooth streams (a robot's, a closed loop's) stay near x_r for many steps.

The threshold is t = min(0.001, 0.1 w_gen, w_prune): below it an RF is neither updated
(w > 0.001), nor the template of a new RF (w_max > 0.1 w_gen), nor pruned (w_sec > w_prune),
and ``w_max ≤ w_gen`` is decided the same way.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import kernels
from .params import LWPRConfig, LWPRParams
from .state import Search
from .store import fields, store_distances


def threshold_distance(cfg: LWPRConfig, params: LWPRParams) -> jax.Array:
    """d_t = sqrt(q_t), q_t the distance where w = min(0.001, 0.1 w_gen, w_prune)."""
    t = jnp.minimum(jnp.minimum(0.001, 0.1 * params.w_gen), params.w_prune)
    return jnp.sqrt(kernels.q_threshold(t, cfg.kernel))


def lipschitz(cfg: LWPRConfig, D: jax.Array) -> jax.Array:
    """L ≥ ‖M‖₂ of each slot's metric from its D row (rows, N) or (rows, N·N)."""
    if cfg.diag_only:
        return jnp.sqrt(jnp.max(D, axis=-1))
    return jnp.sqrt(jnp.sqrt(jnp.sum(D * D, axis=-1)))


def refresh(cfg: LWPRConfig, params: LWPRParams, store, x: jax.Array) -> Search:
    """Candidates and radius at x̂ from one pass over all slots (module docstring)."""
    O, K, C = cfg.n_out, cfg.capacity, cfg.search_size
    q = store_distances(cfg, store, x)
    L = lipschitz(cfg, store.D).reshape(O, K)
    live = jnp.isfinite(q)
    r = jnp.where(live, (jnp.sqrt(jnp.where(live, q, 0.0)) - threshold_distance(cfg, params))
                  / jnp.where(live, L, 1.0), jnp.inf)
    neg, ids = jax.lax.top_k(-r, min(C + 1, K))
    idx = jnp.where(jnp.isfinite(neg[:, :C]), ids[:, :C], -1).astype(jnp.int32)
    rho = jnp.min(-neg[:, C]) if K > C else jnp.asarray(jnp.inf, x.dtype)
    zero = jnp.zeros((), jnp.int32)
    return Search(idx=idx, x_ref=x, rho=rho.astype(x.dtype), valid=rho > 0, n_refresh=zero,
                  n_full=zero)


class Candidates(NamedTuple):
    """The candidate slots at x̂ and their distances."""

    idx: jax.Array  #: (O, C) int32 slot of each output (-1: none).
    q: jax.Array  #: (O, C) distances at x̂, +inf where none or empty.


def candidates(cfg: LWPRConfig, params: LWPRParams, store, search: Search, x: jax.Array):
    """(search', Candidates) at x̂, in slot order: refreshed when x̂ left the radius or the set
    is invalid.

    ``search'.valid`` is False when no candidate set is exact at x̂ (more than C RFs of an
    output are near): the caller then reads all slots.
    """
    O, K = cfg.n_out, cfg.capacity
    dx = x - search.x_ref
    stale = ~search.valid | (jnp.sqrt(jnp.sum(dx * dx)) >= search.rho)

    new = jax.lax.cond(stale, lambda _: refresh(cfg, params, store, x), lambda _: search, None)
    # in slot order, as the pass over all slots sees them: where more RFs are near than the
    # active set holds, both keep the same ones (the lowest slots, `active.select_active`)
    key = jnp.sort(jnp.where(new.idx >= 0, new.idx, K), axis=1)
    new = new._replace(idx=jnp.where(key < K, key, -1),
                       n_refresh=search.n_refresh + stale.astype(jnp.int32),
                       n_full=search.n_full + (stale & ~new.valid).astype(jnp.int32))
    g = (jnp.maximum(new.idx, 0) + (jnp.arange(O, dtype=jnp.int32) * K)[:, None]).reshape(-1)
    active = store.i[g, fields(cfg).active.offset] != 0
    c = store.c[g]
    D = store.D[g].reshape((-1,) + cfg.metric_shape)
    q = kernels.distances(c, D, active & (new.idx.reshape(-1) >= 0), x, cfg.diag_only)
    return new, Candidates(new.idx, q.reshape(O, -1))


def add_slots(search: Search, slot: jax.Array, written: jax.Array) -> Search:
    """``search`` with the new RFs' slots (O,) (where ``written``) among their outputs'
    candidates; invalid if an output's list is full."""
    present = jnp.any(search.idx == slot[:, None], axis=1)
    need = written & ~present
    free = search.idx < 0
    pos = jnp.argmax(free, axis=1)
    room = jnp.any(free, axis=1)
    C = search.idx.shape[1]
    put = need[:, None] & (jnp.arange(C)[None, :] == pos[:, None]) & room[:, None]
    idx = jnp.where(put, slot[:, None], search.idx)
    return search._replace(idx=idx, valid=search.valid & ~jnp.any(need & ~room))


def invalidate(search: Search) -> Search:
    """``search`` marked stale (after a write it did not follow)."""
    return search._replace(valid=jnp.zeros((), bool))
