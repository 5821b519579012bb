"""The model update ``update(state, x, y)`` and ``fit`` over a stream (spec §3)."""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import add_prune, grow, kernels
from . import search as search_lib
from .params import LWPRConfig, LWPRParams, as_input, as_sample, as_stream
from .regression import update_rf
from .state import (
    LWPRState,
    RFStore,
    Search,
    fields,
    layout,
    put_rows,
    store_distances,
    take_rows,
)


class Flags(NamedTuple):
    """Per-output events of one update, each (n_out,) bool, summed into the state's counters."""

    refused: jax.Array  #: an RF was due but the store was full.
    pruned: jax.Array  #: an RF was pruned.
    saturated: jax.Array  #: more RFs had w > 0.001 than the active set holds.
    capped: jax.Array  #: an updated RF needed a PLS direction beyond ``max_reg``.


def update_store(
    cfg: LWPRConfig,
    params: LWPRParams,
    store: RFStore,
    x: jax.Array,
    y: jax.Array,
    ok: jax.Array,
    q: jax.Array | None = None,
    add: bool = True,
    search: Search | None = None,
) -> tuple[RFStore, jax.Array, Flags, Search | None]:
    """All outputs' step ``lwpr_aux_update_one`` on the packed RF store (spec §3.1–§3.4).

    Per output: activations of all K_max slots (O(K·N) with a diagonal metric), then a static
    active set: the ``cfg.top_k`` most active slots of every output are gathered (one gather of
    n_out·top_k packed rows), those with w > 0.001 are updated (vmapped), and scattered back;
    then at most one RF per output is added (if w_max ≤ w_gen) or one pruned (if
    w_sec > w_prune). Nothing changes where ``ok`` is False.

    Args:
      cfg, params: configuration and hyperparameters.
      store: packed RFs, leading axis n_out·K (output-major).
      x: (N,) normalised input; y: (n_out,) normalised targets ŷ; ok: accept the sample.
      q: optional (n_out, K) distances of all slots at x (+inf where empty), when the caller
        has them.
      add: apply the reference's creation rule (static; False when the caller creates RFs
        itself, as the prior learner does: a sample that would create one still prunes
        nothing, and a refusal is the caller's to count).
      search: the candidate cache (`jlwpr._src.search`); without ``q``, the active set is
        found among the candidates (exactly) instead of over all slots.

    Returns:
      (store', ŷ_p, flags, search'): the new store, the (n_out,) a-posteriori predictions
      (normalised), the (n_out,) :class:`Flags` for the counters and the cache (None if none
      was given).
    """
    lay = layout(cfg)
    O, K, A = cfg.n_out, cfg.capacity, cfg.top_k
    view = lay.unpack(jax.tree_util.tree_map(lambda a: a.reshape(O, K, a.shape[-1]), store))
    base = (jnp.arange(O, dtype=jnp.int32) * K)[:, None]
    thr = -kernels.q_threshold(0.001, cfg.kernel)

    def select(q: jax.Array, slots: jax.Array | None = None):
        # on the distances (w is decreasing in q): the exponentials only for the active set
        score = jnp.where(jnp.isfinite(q), -q, -jnp.finfo(q.dtype).max)
        pos, n_above = kernels.select_active(score, A, thr)
        qs = jnp.take_along_axis(q, pos, 1)
        return (pos if slots is None else jnp.take_along_axis(slots, pos, 1)), qs, n_above

    fillers = search is not None and q is None  # the active set may hold empty entries
    if fillers:
        new_search, cand = search_lib.candidates(cfg, params, store, search, x)
        idx, qs, n_above = jax.lax.cond(
            new_search.valid,
            lambda _: select(cand.q, cand.idx),
            lambda _: select(store_distances(cfg, store, x)),
            None,
        )
        search = add_prune.tree_where(ok, new_search, search)
        # a filler slot (-1: fewer live candidates than A) is read from slot 0 and not written
        g = (jnp.maximum(idx, 0) + base).reshape(-1)
        g_write = jnp.where(idx.reshape(-1) >= 0, g, O * K + jnp.arange(O * A, dtype=jnp.int32))
    else:
        if q is None:
            q = store_distances(cfg, store, x)
        idx, qs, n_above = select(q)
        g = g_write = (idx + base).reshape(-1)
    sub = lay.unpack(take_rows(store, g))
    qf = qs.reshape(-1)
    live = jnp.isfinite(qf)
    wf, dwf, ddwf = kernels.kernel(jnp.where(live, qf, 0.0), cfg.kernel)
    wf, dwf, ddwf = (jnp.where(live, a, 0.0) for a in (wf, dwf, ddwf))
    wk = wf.reshape(O, A)
    yf = jnp.repeat(y, A)
    new, yp_rf, capped = jax.vmap(
        lambda rf, yy, a, b, c: update_rf(cfg, params, rf, x, yy, a, b, c)
    )(sub, yf, wf, dwf, ddwf)
    upd = ok & (wf > 0.001)
    capped = jnp.any((upd & capped).reshape(O, A), axis=1)
    new = add_prune.tree_where(upd, new, sub)
    rows = lay.pack(new, store.f.dtype)
    contrib = (upd & new.trustworthy).reshape(O, A)
    wc = jnp.where(contrib, wk, 0.0)
    sw = jnp.sum(wc, 1)
    ypc = jnp.where(contrib, yp_rf.reshape(O, A), 0.0)
    yp = jnp.where(sw > 0, jnp.sum(wc * ypc, 1) / jnp.where(sw > 0, sw, 1.0), 0.0)
    saturated = ok & (n_above > A)

    # add (spec §3.3), else prune. The template and the pruning candidates are the post-update
    # rows 0 and 1 of each output's active set; all reads happen before the writes below so that
    # XLA updates the store in place.
    w_max, w_sec = wk[:, 0], wk[:, 1]
    g2 = g.reshape(O, A)
    g_max, g_sec = g2[:, 0], g2[:, 1]
    first2 = jax.tree_util.tree_map(lambda a: a.reshape((O, A) + a.shape[1:])[:, :2], new)
    tmpl = jax.tree_util.tree_map(lambda a: a[:, 0], first2)
    D_sec = first2.D[:, 1]
    do_add = ok & (w_max <= params.w_gen)
    if add:
        new_rf = jax.vmap(
            lambda t_, yy, wm: add_prune.template_or_init(cfg, params, t_, x, yy, wm)
        )(tmpl, y, w_max)
        slot, has_free = kernels.first_free(view.active)
        slot = slot + base[:, 0]
        written = do_add & has_free
        refused = do_add & ~has_free
        new_rows = lay.pack(new_rf, store.f.dtype)
        slot = jnp.where(written, slot, O * K)  # out of bounds: the write is dropped
    else:
        refused = jnp.zeros_like(do_add)
    do_prune = ok & ~do_add & (w_sec > params.w_prune)
    victim = add_prune.prune_index(cfg, tmpl.D, D_sec, g_max, g_sec)
    # victim is in the active set; its updated int row is in ``rows.i``
    ni2 = rows.i.reshape(O, A, -1)
    off = fields(cfg).active.offset
    is_max = victim == g_max
    vrow = jnp.where(is_max[:, None], ni2[:, 0], ni2[:, 1])
    vrow = vrow.at[:, off].set(jnp.where(do_prune, 0, vrow[:, off]))
    ni2 = ni2.at[:, 0].set(jnp.where((do_prune & is_max)[:, None], vrow, ni2[:, 0]))
    ni2 = ni2.at[:, 1].set(jnp.where((do_prune & ~is_max)[:, None], vrow, ni2[:, 1]))
    rows = rows._replace(i=ni2.reshape(O * A, -1))

    # writes: the active set, then the new RFs (a new RF's slot is free, so when it lies in the
    # active set its row there is unchanged and the later write wins)
    store = put_rows(store, g_write, rows, drop=fillers)
    if add:
        store = put_rows(store, slot, new_rows, drop=True)
        if search is not None:
            search = search_lib.add_slots(search, slot - base[:, 0], written)
    return store, yp, Flags(refused, do_prune, saturated, capped), search


def update_impl(
    state: LWPRState,
    x: Any,
    y: Any,
    q: jax.Array | None = None,
    add: bool = True,
    valid: jax.Array | bool = True,
) -> tuple[LWPRState, jax.Array]:
    """Un-jitted body of :func:`update` (``q``, ``add``: as in :func:`update_store`); where
    ``valid`` is False (the padding of a chunk) the state is returned unchanged."""
    cfg, p = state.config, state.params
    x, y = as_sample(cfg, x, y, p.w_gen.dtype)
    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y))
    ok = finite & valid
    xn = jnp.where(ok, x, 0.0) / p.norm_in
    yn = jnp.where(ok, y, 0.0) / p.norm_out
    use_search = cfg.uses_search and q is None
    store, yp, fl, search = update_store(
        cfg, p, state.store, xn, yn, ok, q, add, state.search if use_search else None
    )
    i32 = jnp.int32
    state = state._replace(
        store=store,
        search=search if use_search else search_lib.invalidate(state.search),
        n_data=state.n_data + ok.astype(i32),
        n_skipped=state.n_skipped + (~finite & valid).astype(i32),
        n_refused=state.n_refused + fl.refused.astype(i32),
        n_pruned=state.n_pruned + fl.pruned.astype(i32),
        n_saturated=state.n_saturated + fl.saturated.astype(i32),
        n_capped=state.n_capped + fl.capped.astype(i32),
    )
    return state, yp * p.norm_out


def update(state: LWPRState, x: jax.Array, y: jax.Array) -> tuple[LWPRState, jax.Array]:
    """One LWPR update with the sample (x, y) (``lwpr_update``, spec §3).

    Each output's RF set is updated independently. A sample with a non-finite entry in x or y
    is skipped and counted in ``n_skipped``; the state is otherwise unchanged. Called eagerly,
    the model grows when the update needs it (``docs/growth.md``); inside ``jit`` it keeps its
    sizes (allocate them first with `jlwpr.at_limits` or `jlwpr.resize`).

    Args:
      state: the model.
      x: (n_in,) raw input.
      y: (n_out,) raw target (a scalar is accepted for n_out = 1).

    Returns:
      (state', yp): the new model and the a-posteriori prediction (n_out,) made during the
      update (spec §3.4: only updated, trustworthy RFs; 0 if there are none).
    """
    as_sample(state.config, x, y, state.params.w_gen.dtype)  # raise before tracing
    if grow.is_traced(state, x, y):
        return _update(state, x, y)
    return grow.run_growing(lambda s: _update(s, x, y), state)


_update = jax.jit(update_impl)


def fit(
    state: LWPRState, X: jax.Array, Y: jax.Array, *, chunk: int = grow.DEFAULT_CHUNK
) -> tuple[LWPRState, jax.Array]:
    """Feed a stream of samples in order: :func:`update` per sample, in compiled chunks.

    Called eagerly, the samples run as jitted ``lax.scan`` s of ``chunk`` samples, and the
    model grows between them (``docs/growth.md``): its capacity, active set and PLS depth
    follow what it needs, up to the limits given to `init`, and the result is that of a model
    allocated at those limits. Inside ``jit`` or ``vmap`` sizes cannot change: the model is
    resized to its limits (`grow.at_limits`) and run as one scan.

    Args:
      state: the model.
      X: (T, n_in) inputs; Y: (T, n_out) targets ((T,) accepted for n_out = 1).
      chunk: samples per compiled chunk (one compilation per chunk length and size).

    Returns:
      (state', Yp): the final model and the (T, n_out) a-posteriori predictions.
    """
    X, Y = as_stream(state.config, X, Y, state.params.w_gen.dtype)
    if grow.is_traced(state, X, Y):
        return _fit_chunk(grow.at_limits(state), X, Y, jnp.ones(X.shape[0], bool))
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    return grow.fit_chunked(_fit_chunk, state, X, Y, chunk)


@jax.jit
def _fit_chunk(
    state: LWPRState, X: jax.Array, Y: jax.Array, valid: jax.Array
) -> tuple[LWPRState, jax.Array]:
    """One ``lax.scan`` of :func:`update` over the rows of (X, Y) marked ``valid``."""
    return jax.lax.scan(
        lambda s, xyv: update_impl(s, xyv[0], xyv[1], valid=xyv[2]), state, (X, Y, valid)
    )


@functools.partial(jax.jit, static_argnames=("output",))
def add_rf(
    state: LWPRState,
    x: jax.Array,
    value: jax.Array,
    slope: jax.Array | None = None,
    *,
    output: int = 0,
) -> LWPRState:
    """Create one RF at x for ``output`` holding a given local model (spec §3.3, §9).

    In raw units the model is y(x') = value + slopeᵀ(x' − x). It is converted to normalised
    units (b = value/norm_out, g_j = slope_j · norm_in_j / norm_out) and written into the first
    free slot with the init metric (init_D, init_alpha). With ``slope``, the RF is seeded as if κ
    (``params.kappa``) samples had produced the model, predicts exactly that model from birth
    and counts as trustworthy; without, it is the reference's fresh RF (beta0 = value/norm_out, R = 2).
    If the capacity is full, the RF is refused and counted in ``n_refused``; an RF whose model
    is not finite is rejected and counted in ``n_rejected``.

    Args:
      state: the model.
      x: (n_in,) raw centre.
      value: raw intercept at x (scalar).
      slope: optional (n_in,) raw gradient.
      output: output index (static).

    Returns:
      The new state.
    """
    cfg, p = state.config, state.params
    dt = p.w_gen.dtype
    if not 0 <= output < cfg.n_out:
        raise ValueError(f"output must be in [0, {cfg.n_out}), got {output}")
    x = as_input(cfg, x, dt)
    xn = x / p.norm_in
    b = jnp.asarray(value, dt) / p.norm_out[output]
    g = None
    if slope is not None:
        slope = jnp.asarray(slope, dt)
        if slope.shape != (cfg.n_in,):
            raise ValueError(f"slope must have shape ({cfg.n_in},), got {slope.shape}")
        g = slope * p.norm_in / p.norm_out[output]
    rf = add_prune.make_rf(
        cfg, p, xn, p.init_M, p.init_D, p.init_alpha, b, min(2, cfg.n_in), slope=g
    )
    O = cfg.n_out
    rfs = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (O,) + jnp.shape(a)), rf)
    do = jnp.arange(O) == output
    store, written, refused = add_prune.write_new(cfg, state.store, state.rfs.active, rfs, do)
    state = state._replace(store=store, n_refused=state.n_refused + refused.astype(jnp.int32),
                           search=search_lib.invalidate(state.search))
    return add_prune.count_rejected(state, do, written, refused)
