"""Finding the RFs a query activates without reading every slot (``docs/growth.md``, Search).

A box index over each output's slots in blocks of `BLOCK` consecutive slots. Slots are taken
lowest first as RFs are created, so on a stream that moves smoothly (a robot's, a closed
loop's) a block holds RFs created near each other, along a stretch of the path.

**The bound.** An RF's distance q_k(x) = (x − c_k)ᵀ D_k (x − c_k) is at least Σ_n g_kn (x_n −
c_kn)² with per-coordinate weights g_k ≥ 0: g_k = D_k for a diagonal metric, and for a full
one Gershgorin's g_kn = max(0, D_nn − Σ_{m≠n} |D_nm|) (since |2 D_nm dx_n dx_m| ≤ |D_nm|(dx_n² +
dx_m²)). Each block keeps, per coordinate, the smallest weight G_b = min_k g_k and the box
[lo_b, hi_b] of its centres; with gap_bn(x) = max(lo_bn − x_n, x_n − hi_bn, 0) ≤ |x_n − c_kn|,

    q_k(x) ≥ LB_b(x) = Σ_n G_bn gap_bn(x)²   for every RF k of block b.

An RF has w > t only where q < q_t, so a block with LB_b(x) ≥ q_t holds no RF above t.

**The candidates** at x̂ are the slots of the blocks with LB < q_t, up to ``search_size`` /
`BLOCK` blocks per output; where more blocks of an output pass, the step reads all slots
(counted in ``n_full``). The box test reads 3N floats per block instead of 2N per slot.

**Why it stays exact.** The boxes only widen: a new RF (`note_rows`) takes the min/max into
its block's box and weights, and so does every RF an update changed (its metric moved); a
pruned RF leaves its box as it was (still a bound). The threshold is t = min(0.001, 0.1 w_gen,
w_prune): below it an RF is neither updated (w > 0.001), nor the template of a new RF (w_max >
0.1 w_gen), nor pruned (w_sec > w_prune), and ``w_max ≤ w_gen`` is decided the same way, so
the candidates select the active set, the counts and the creation/pruning decisions of the
pass over all slots; only the order of floating-point sums can differ.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import kernels, masks
from .config import LWPRConfig
from .params import LWPRParams
from .state import BLOCK, Search
from .store import fields


def threshold_distance(cfg: LWPRConfig, params: LWPRParams) -> jax.Array:
    """q_t: the distance below which w > min(0.001, 0.1 w_gen, w_prune)."""
    t = jnp.minimum(jnp.minimum(0.001, 0.1 * params.w_gen), params.w_prune)
    return kernels.q_threshold(t, cfg.kernel)


def bound_weights(cfg: LWPRConfig, D: jax.Array) -> jax.Array:
    """Per-coordinate weights g ≥ 0 with dxᵀ D dx ≥ Σ_n g_n dx_n², (rows, N), from D rows
    (rows, N) or (rows, N·N) (module docstring)."""
    if cfg.diag_only:
        return D
    N = cfg.n_in
    D = D.reshape((-1, N, N))
    diag = jnp.diagonal(D, axis1=1, axis2=2)
    off = jnp.sum(jnp.abs(D), axis=2) - jnp.abs(diag)
    return jnp.maximum(diag - off, 0.0)


def _blocked(cfg: LWPRConfig, a: jax.Array, fill) -> jax.Array:
    """(n_out·K, N) rows as (n_out, blocks, BLOCK, N), the last block padded with ``fill``."""
    O, K = cfg.n_out, cfg.capacity
    nb = -(-K // BLOCK)
    a = a.reshape(O, K, -1)
    a = jnp.pad(a, ((0, 0), (0, nb * BLOCK - K), (0, 0)), constant_values=fill)
    return a.reshape(O, nb, BLOCK, a.shape[-1])


def build(cfg: LWPRConfig, store, search: Search) -> Search:
    """The boxes and weights of all blocks from one pass over the store (``search``'s counters
    kept, ``n_refresh`` advanced)."""
    off = fields(cfg).active.offset
    live = _blocked(cfg, store.i[:, off : off + 1], 0) != 0
    c = _blocked(cfg, store.c, 0.0)
    g = _blocked(cfg, bound_weights(cfg, store.D), 0.0)
    inf = jnp.asarray(jnp.inf, c.dtype)
    return search._replace(
        lo=jnp.min(jnp.where(live, c, inf), axis=2),
        hi=jnp.max(jnp.where(live, c, -inf), axis=2),
        g=jnp.min(jnp.where(live, g, inf), axis=2),
        valid=jnp.ones((), bool),
        n_refresh=search.n_refresh + 1,
    )


class Candidates(NamedTuple):
    """The candidate slots at x̂ and their distances."""

    idx: jax.Array  #: (O, C) int32 slot of each output, ascending (-1: none).
    q: jax.Array  #: (O, C) distances at x̂, +inf where none or empty.
    exact: jax.Array  #: () bool: they hold every RF above the threshold (else read all slots).


def candidates(cfg: LWPRConfig, params: LWPRParams, store, search: Search, x: jax.Array):
    """(search', Candidates) at x̂: the slots of the blocks whose bound is below q_t (module
    docstring), in slot order; the boxes are built first where they do not follow the store.
    """
    O, K = cfg.n_out, cfg.capacity
    P = -(-cfg.search_size // BLOCK)
    new = jax.lax.cond(search.valid, lambda _: search, lambda _: build(cfg, store, search), None)
    gap = jnp.maximum(jnp.maximum(new.lo - x, x - new.hi), 0.0)
    # an empty block has lo = +inf and g = +inf: its bound is +inf
    near = jnp.sum(new.g * gap * gap, axis=-1) < threshold_distance(cfg, params)
    exact = jnp.all(jnp.sum(near, axis=1, dtype=jnp.int32) <= P)
    blk = masks.first_n(near, P)
    idx = jnp.where(blk[..., None] >= 0, blk[..., None] * BLOCK + jnp.arange(BLOCK), -1)
    idx = idx.reshape(O, P * BLOCK)
    idx = jnp.where(idx < K, idx, -1).astype(jnp.int32)
    rows = (jnp.maximum(idx, 0) + (jnp.arange(O, dtype=jnp.int32) * K)[:, None]).reshape(-1)
    active = store.i[rows, fields(cfg).active.offset] != 0
    D = store.D[rows].reshape((-1,) + cfg.metric_shape)
    q = kernels.distances(store.c[rows], D, active & (idx.reshape(-1) >= 0), x, cfg.diag_only)
    new = new._replace(n_full=new.n_full + (~exact).astype(jnp.int32))
    return new, Candidates(idx, q.reshape(O, -1), exact)


def note_rows(cfg: LWPRConfig, search: Search, rows: jax.Array, written: jax.Array,
              c: jax.Array | None, D: jax.Array) -> Search:
    """``search`` after the store rows ``rows`` (M,) (output-major, as ``o·K + k``) were
    written, where ``written``, with metrics ``D`` and centres ``c`` (M, N) (None: the centres
    did not move): their blocks' boxes and weights widen to hold them (module docstring)."""
    O, K, N = cfg.n_out, cfg.capacity, cfg.n_in
    nb = search.lo.shape[1]
    flat = jnp.where(written, (rows // K) * nb + (rows % K) // BLOCK, O * nb)  # else dropped

    def widen(a, v, op):
        return getattr(a.reshape(O * nb, N).at[flat], op)(v, mode="drop").reshape(O, nb, N)

    search = search._replace(g=widen(search.g, bound_weights(cfg, D), "min"))
    if c is None:
        return search
    return search._replace(lo=widen(search.lo, c, "min"), hi=widen(search.hi, c, "max"))


def invalidate(search: Search) -> Search:
    """``search`` marked stale (after a write it did not follow): rebuilt at its next use."""
    return search._replace(valid=jnp.zeros((), bool))
