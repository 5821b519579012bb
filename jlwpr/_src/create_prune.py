"""Creating receptive fields (the reference's template rule, or a given linear model) and
pruning (docs/algorithm.md §3.3, §9)."""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import active as active_lib
from . import metric_rules
from .config import LWPRConfig
from .params import LWPRParams
from .rf import RFState, make_rf
from .store import RFStore, fields, layout, put_rows


def write_new(
    cfg: LWPRConfig, store: RFStore, active: jax.Array, rf: RFState, do: jax.Array
) -> tuple[RFStore, jax.Array, jax.Array]:
    """Write one new RF per output into that output's first free slot, where ``do`` (docs/algorithm.md §8).

    Cost O(n_out · size of one RF). When an output's capacity is full nothing is overwritten and
    the RF is refused. An RF with any non-finite float (a NaN or infinite centre, intercept,
    slope or metric, e.g. from a prior or its Jacobian that is not finite at x) is rejected:
    not written (once written it would make every later prediction of its output NaN) and
    not counted as refused (more capacity would not help); `rejected` gives its count.

    Args:
      cfg: configuration.
      store: packed RFs (leading axis n_out · K_max).
      active: (n_out, K_max) live mask.
      rf: the new RFs, leading axis n_out.
      do: (n_out,) whether to create.

    Returns:
      (store', written, refused), the flags of shape (n_out,): written, and refused because
      the capacity was full (a non-finite RF where ``do`` is neither).
    """
    slot, has_free = active_lib.first_free(active)
    rows = layout(cfg).pack(rf, store.f.dtype)
    finite = finite_rows(rows)
    written = do & has_free & finite
    g = slot + jnp.arange(cfg.n_out, dtype=jnp.int32) * cfg.capacity
    g = jnp.where(written, g, cfg.n_out * cfg.capacity)  # out of bounds: dropped
    return put_rows(store, g, rows, drop=True), written, do & ~has_free


def rejected(do: jax.Array, written: jax.Array, refused: jax.Array) -> jax.Array:
    """The int32 count (per output) of new RFs that `write_new` rejected as non-finite: due,
    not refused for capacity, and not written (for ``n_rejected``)."""
    return (do & ~written & ~refused).astype(jnp.int32)


def count_rejected(state: Any, do: jax.Array, written: jax.Array, refused: jax.Array) -> Any:
    """``state`` (an `LWPRState`) with `rejected` added to its ``n_rejected`` counter."""
    return state._replace(n_rejected=state.n_rejected + rejected(do, written, refused))


def finite_rows(rows: RFStore) -> jax.Array:
    """Whether every float of each packed RF row is finite, shape of the rows' leading axes."""
    ok = [jnp.all(jnp.isfinite(a), axis=-1) for a in (rows.f, rows.c, rows.D, rows.lin)]
    return functools.reduce(jnp.logical_and, ok)


def template_or_init(
    cfg: LWPRConfig,
    params: LWPRParams,
    tmpl: RFState,
    x: jax.Array,
    y: jax.Array,
    w_max: jax.Array,
) -> RFState:
    """The new RF of the reference's creation rule at x̂ (docs/algorithm.md §3.3, §5.2).

    If w_max > 0.1 w_gen and the most active RF ``tmpl`` is trustworthy, copy its D, M, α and
    nReg and its beta0; otherwise D = init_D, M = init_M, α = init_alpha, beta0 = ŷ,
    R = 2 (1 if N = 1). (One output; ``tmpl`` without leading axes.)
    """
    use = (w_max > 0.1 * params.w_gen) & tmpl.trustworthy & tmpl.active
    M = jnp.where(use, tmpl.M, params.init_M)
    D = jnp.where(use, tmpl.D, params.init_D)
    n_reg = jnp.where(use, tmpl.n_reg, min(2, cfg.n_in))
    beta0 = jnp.where(use, tmpl.beta0, y)
    if metric_rules.is_reference_state(tmpl.opt):
        alpha = jnp.where(use, tmpl.opt[1].alpha, params.init_alpha)
        return make_rf(cfg, params, x, M, D, alpha, beta0, n_reg)
    return make_rf(cfg, params, x, M, D, None, beta0, n_reg)


def prune_index(
    cfg: LWPRConfig, D_max: jax.Array, D_sec: jax.Array, i_max: jax.Array, i_sec: jax.Array
) -> jax.Array:
    """Which of (i_max, i_sec), with metrics D_max, D_sec, to prune (docs/algorithm.md §3.3).

    ``"narrower"`` (default, Matlab/doc): remove the larger trace(D); ``"wider"`` (C library):
    remove the smaller trace. Ties remove i_sec, as the C code does.
    """

    def tr(D: jax.Array) -> jax.Array:
        return jnp.sum(D, -1) if cfg.diag_only else jnp.trace(D, axis1=-2, axis2=-1)

    t_max, t_sec = tr(D_max), tr(D_sec)
    if cfg.prune == "narrower":
        return jnp.where(t_max > t_sec, i_max, i_sec)
    return jnp.where(t_max < t_sec, i_max, i_sec)


class Edits(NamedTuple):
    """What `add_or_prune` decided for one update, per output."""

    rows: RFStore  #: the active set's updated rows, a pruned RF's slot marked free.
    new_rows: RFStore | None  #: the new RFs' rows (None without the creation rule).
    slot: jax.Array | None  #: (n_out,) their store rows (out of bounds: not written).
    written: jax.Array  #: (n_out,) a new RF is written.
    refused: jax.Array  #: (n_out,) a new RF was due but the store is full.
    pruned: jax.Array  #: (n_out,) an RF was pruned.


def add_or_prune(
    cfg: LWPRConfig,
    params: LWPRParams,
    store: RFStore,
    new: RFState,
    rows: RFStore,
    read: jax.Array,
    w: jax.Array,
    x: jax.Array,
    y: jax.Array,
    ok: jax.Array,
    add: bool,
) -> Edits:
    """Per output, add an RF where w_max ≤ w_gen, else prune one of the two most active where
    w_sec > w_prune (docs/algorithm.md §3.3).

    The template and the pruning candidates are the post-update entries 0 and 1 of each
    output's active set (``new``: unpacked, ``rows``: packed, leading axis n_out·A for the
    first A ≥ 2 entries of each output; ``read``: their store rows; ``w``: (n_out, A)
    activations). Nothing is written here: the caller
    scatters ``rows`` and then the new RFs, so that every read happens before the writes and
    XLA updates the store in place.
    """
    (O, A), K = w.shape, cfg.capacity
    w_max, w_sec = w[:, 0], w[:, 1]
    g2 = read.reshape(O, A)
    g_max, g_sec = g2[:, 0], g2[:, 1]
    first2 = jax.tree_util.tree_map(lambda a: a.reshape((O, A) + a.shape[1:])[:, :2], new)
    tmpl = jax.tree_util.tree_map(lambda a: a[:, 0], first2)
    do_add = ok & (w_max <= params.w_gen)
    new_rows = slot = None
    written = refused = jnp.zeros_like(do_add)
    if add:
        new_rf = jax.vmap(
            lambda t_, yy, wm: template_or_init(cfg, params, t_, x, yy, wm)
        )(tmpl, y, w_max)
        live = store.i[:, fields(cfg).active.offset].reshape(O, K) != 0
        free, has_free = active_lib.first_free(live)
        written = do_add & has_free
        refused = do_add & ~has_free
        new_rows = layout(cfg).pack(new_rf, store.f.dtype)
        # out of bounds where not written: the write is dropped
        slot = jnp.where(written, free + jnp.arange(O, dtype=jnp.int32) * K, O * K)
    pruned = ok & ~do_add & (w_sec > params.w_prune)
    victim = prune_index(cfg, tmpl.D, first2.D[:, 1], g_max, g_sec)
    # the victim is entry 0 or 1 of the active set: clear its live flag in the updated int rows
    ni2 = rows.i.reshape(O, A, -1)
    off = fields(cfg).active.offset
    is_max = victim == g_max
    vrow = jnp.where(is_max[:, None], ni2[:, 0], ni2[:, 1])
    vrow = vrow.at[:, off].set(jnp.where(pruned, 0, vrow[:, off]))
    ni2 = ni2.at[:, 0].set(jnp.where((pruned & is_max)[:, None], vrow, ni2[:, 0]))
    ni2 = ni2.at[:, 1].set(jnp.where((pruned & ~is_max)[:, None], vrow, ni2[:, 1]))
    return Edits(rows._replace(i=ni2.reshape(O * A, -1)), new_rows, slot, written, refused,
                 pruned)
