"""The model update ``update(state, x, y)`` and ``fit`` over a stream (docs/algorithm.md §3)."""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import active as active_lib
from . import create_prune, grow, kernels, metric, pls
from . import search as search_lib
from .params import LWPRConfig, LWPRParams, as_input, as_sample, as_stream
from .rf import RFState, linear_model, make_rf, tree_where
from .state import LWPRState, Search
from .store import RFStore, layout, put_rows, take_rows


class Flags(NamedTuple):
    """Per-output events of one update, each (n_out,) bool, summed into the state's counters."""

    refused: jax.Array  #: an RF was due but the store was full.
    pruned: jax.Array  #: an RF was pruned.
    saturated: jax.Array  #: more RFs had w > 0.001 than the active set holds.
    capped: jax.Array  #: an updated RF needed a PLS direction beyond ``max_reg``.


def update_rf(
    cfg: LWPRConfig,
    params: LWPRParams,
    rf: RFState,
    x: jax.Array,
    y: jax.Array,
    w: jax.Array,
    dwdq: jax.Array,
    ddwdqdq: jax.Array,
) -> tuple[RFState, jax.Array, jax.Array]:
    """One RF's update with (x̂, ŷ) at activation w, in the reference's order
    (docs/algorithm.md §3.2 a–e).

    Returns:
      (rf', yp, capped): the updated RF, its a-posteriori prediction, and whether it needed a
      PLS direction beyond ``cfg.max_reg`` (`pls.check_add_projection`).
    """
    rf, res = pls.pls_step(cfg, rf, x, y, w)  # (a) means, (b) PLS
    if cfg.update_D:  # (c) the distance metric
        rf = metric.update_metric(cfg, params, rf, x, w, dwdq, ddwdqdq, res.e_cv, res.e, res.s)
    rf, capped = pls.check_add_projection(cfg, params, rf)  # (d) a new direction
    rf = pls.advance_counters(cfg, params, rf)  # (e) n_data, λ
    if cfg.linear_cache:
        rf = rf._replace(lin=linear_model(cfg, rf))
    return rf, res.yp, capped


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
    """All outputs' step ``lwpr_aux_update_one`` on the packed store (docs/algorithm.md §3).

    select the active set -> gather its rows -> ``vmap(update_rf)`` over the RFs with
    w > 0.001 -> the a-posteriori prediction -> add or prune one RF per output -> scatter.
    With ``cfg.active_block`` the first block of each output's active set is updated so, and
    the rest in blocks, as many as the sample activates (`_update_rest`).
    Nothing changes where ``ok`` is False.

    Args:
      cfg, params: configuration and hyperparameters.
      store: packed RFs, leading axis n_out·K (output-major).
      x: (N,) normalised input; y: (n_out,) normalised targets ŷ; ok: accept the sample.
      q: optional (n_out, K) distances of all slots at x (+inf where empty), when the caller
        has them.
      add: apply the reference's creation rule (static; False when the caller creates RFs
        itself, as the prior learner does: a sample that would create one still prunes
        nothing, and a refusal is the caller's to count).
      search: the box index (`jlwpr._src.search`); without ``q``, the active set is found
        among its candidates (exactly) instead of over all slots.

    Returns:
      (store', ŷ_p, flags, search'): the new store, the (n_out,) a-posteriori predictions
      (normalised), the (n_out,) :class:`Flags` for the counters and the cache (None if none
      was given).
    """
    lay = layout(cfg)
    O, A = cfg.n_out, cfg.top_k
    H = min(A, cfg.active_block) if cfg.active_block else A
    act, search = active_lib.find_active(cfg, params, store, x, ok, q, search)
    live = jnp.isfinite(act.q)
    w, dwdq, ddwdqdq = (jnp.where(live, k, 0.0)
                        for k in kernels.kernel(jnp.where(live, act.q, 0.0), cfg.kernel))
    read, write = act.read.reshape(O, A), act.write.reshape(O, A)

    def head(a: jax.Array) -> jax.Array:
        return a[:, :H].reshape(-1)

    def tail(a: jax.Array) -> jax.Array:
        return a[:, H:].reshape(-1)

    if H < A:  # the rest of the active set, as far as the sample activates it; first, so that
        # the loop is the last reader of the store it is given and updates it in place
        store, rest, rest_capped = _update_rest(
            cfg, params, store, x, y, ok & (tail(w) > 0.001), tail(read), tail(write),
            (tail(w), tail(dwdq), tail(ddwdqdq)), jnp.repeat(jnp.arange(O), A - H))
    sub = lay.unpack(take_rows(store, head(read)))
    new, yp_rf, capped = _update_rows(cfg, params, sub, x, jnp.repeat(y, H),
                                      (head(w), head(dwdq), head(ddwdqdq)))
    upd = ok & (head(w) > 0.001)
    new = tree_where(upd, new, sub)
    sums = _weighted(upd & new.trustworthy, head(w), yp_rf, jnp.repeat(jnp.arange(O), H), O)
    capped = jnp.any((upd & capped).reshape(O, H), axis=1)
    if H < A:
        sums = jax.tree_util.tree_map(jnp.add, sums, rest)
        capped = capped | rest_capped
    edits = create_prune.add_or_prune(cfg, params, store, new, lay.pack(new, store.f.dtype),
                                      head(read), w[:, :H], x, y, ok, add)
    sw, swy = sums
    yp = jnp.where(sw > 0, swy / jnp.where(sw > 0, sw, 1.0), 0.0)
    # the active set, then the new RFs (a new RF's slot is free, so when it lies in the active
    # set its row there is unchanged and the later write wins)
    store = put_rows(store, head(write), edits.rows, drop=True)
    if add:
        store = put_rows(store, edits.slot, edits.new_rows, drop=True)
    if search is not None:  # the boxes follow the metrics the update changed and the new RFs
        seen = act.slots.reshape(-1) >= 0
        search = search_lib.note_rows(cfg, search, act.read, seen, None, store.D[act.read])
        if add:
            search = search_lib.note_rows(cfg, search, edits.slot, edits.written,
                                          edits.new_rows.c, edits.new_rows.D)
    flags = Flags(refused=edits.refused, pruned=edits.pruned, saturated=ok & (act.n_above > A),
                  capped=capped)
    return store, yp, flags, search


def _update_rows(cfg, params, rows: RFState, x, y, kern) -> tuple[RFState, jax.Array, jax.Array]:
    """`update_rf` mapped over gathered rows with their targets ``y`` and ``kern`` = (w, w', w'')."""
    return jax.vmap(lambda rf, yy, a, b, c: update_rf(cfg, params, rf, x, yy, a, b, c))(
        rows, y, *kern)


def _weighted(contrib: jax.Array, w: jax.Array, yp_rf: jax.Array, out: jax.Array, O: int):
    """(Σ w, Σ w ŷ_k) per output over the entries ``contrib`` (``out``: each entry's output),
    the two sums of the a-posteriori prediction ŷ_p = Σ w ŷ_k / Σ w (docs/algorithm.md §3.4)."""
    one = (out[:, None] == jnp.arange(O)[None, :]) & contrib[:, None]
    wc = jnp.where(one, w[:, None], 0.0)
    return jnp.sum(wc, 0), jnp.sum(wc * jnp.where(contrib, yp_rf, 0.0)[:, None], 0)


def _update_rest(cfg, params, store, x, y, upd, read, write, kern, out):
    """The updates of the entries ``upd`` of the active set beyond each output's first block
    (their store rows ``read``/``write``, activations ``kern`` = (w, w', w''), outputs
    ``out``), in blocks of ``cfg.active_block`` rows: a loop of ⌈#upd / block⌉ trips.

    These RFs are neither templates nor pruned (those are entries 0 and 1), and their rows
    are disjoint from the first blocks' and from a new RF's, so the order of the writes does
    not matter. Returns (store', (Σ w, Σ w ŷ_k) per output, capped per output).
    """
    lay = layout(cfg)
    B, O, n = cfg.active_block, cfg.n_out, read.shape[0]
    order = active_lib.first_n(upd[None, :], n)[0]
    order = jnp.concatenate([order, jnp.full((-n % B,), -1, jnp.int32)])
    oob = cfg.n_out * cfg.capacity + jnp.arange(B, dtype=jnp.int32)
    zero = jnp.zeros((O,), x.dtype)

    def body(carry):
        b, store, sw, swy, capped = carry
        e = jax.lax.dynamic_slice(order, (b * B,), (B,))
        on = e >= 0
        e = jnp.maximum(e, 0)
        o = out[e]
        sub = lay.unpack(take_rows(store, read[e]))
        w = kern[0][e]
        new, yp_rf, cap = _update_rows(cfg, params, sub, x, y[o], tuple(k[e] for k in kern))
        store = put_rows(store, jnp.where(on, write[e], oob), lay.pack(new, store.f.dtype),
                         drop=True)
        s = _weighted(on & new.trustworthy, w, yp_rf, o, O)
        hit = (o[:, None] == jnp.arange(O)[None, :]) & (on & cap)[:, None]
        return b + 1, store, sw + s[0], swy + s[1], capped | jnp.any(hit, 0)

    count = jnp.sum(upd, dtype=jnp.int32)
    _, store, sw, swy, capped = jax.lax.while_loop(
        lambda c: c[0] * B < count, body,
        (jnp.zeros((), jnp.int32), store, zero, zero, jnp.zeros((O,), bool)))
    return store, (sw, swy), capped


def update_impl(
    state: LWPRState,
    x: Any,
    y: Any,
    q: jax.Array | None = None,
    add: bool = True,
) -> tuple[LWPRState, jax.Array]:
    """Un-jitted body of :func:`update` (``q``, ``add``: as in :func:`update_store`)."""
    cfg, p = state.config, state.params
    x, y = as_sample(cfg, x, y, p.w_gen.dtype)
    ok = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y))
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
        n_skipped=state.n_skipped + (~ok).astype(i32),
        n_refused=state.n_refused + fl.refused.astype(i32),
        n_pruned=state.n_pruned + fl.pruned.astype(i32),
        n_saturated=state.n_saturated + fl.saturated.astype(i32),
        n_capped=state.n_capped + fl.capped.astype(i32),
    )
    return state, yp * p.norm_out


def update(state: LWPRState, x: jax.Array, y: jax.Array) -> tuple[LWPRState, jax.Array]:
    """One LWPR update with the sample (x, y) (``lwpr_update``, docs/algorithm.md §3).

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
      update (docs/algorithm.md §3.4: only updated, trustworthy RFs; 0 if there are none).
    """
    x, y = as_sample(state.config, x, y, state.params.w_gen.dtype)  # raise before tracing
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
    resized to its limits (`grow.at_limits`) and run as one scan, its active set updated as
    one vectorised block (``active_block=0``: a loop over blocks would select the whole store
    at every trip under ``vmap``); the model returned keeps its own ``active_block``, so an
    eager update after a jitted `fit` takes its blocks again.

    Args:
      state: the model.
      X: (T, n_in) inputs; Y: (T, n_out) targets ((T,) accepted for n_out = 1).
      chunk: samples per compiled chunk (one compilation per chunk length and size; the last
        chunk is padded, and a shorter stream runs as one chunk padded to the next power of
        two: the padding rows are skipped).

    Returns:
      (state', Yp): the final model and the (T, n_out) a-posteriori predictions.
    """
    X, Y = as_stream(state.config, X, Y, state.params.w_gen.dtype)
    if grow.is_traced(state, X, Y):  # perhaps under vmap: the active set in one update
        block = state.config.active_block
        state = grow.resize(grow.at_limits(state), active_block=0)
        state, Yp = fit_chunk(state, X, Y, jnp.ones(X.shape[0], bool))
        return grow.resize(state, active_block=block), Yp  # how it ran, not what it is
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    return grow.fit_chunked(fit_chunk, state, X, Y, chunk)


def scan_valid(step, state: Any, X: jax.Array, Y: jax.Array, valid: jax.Array):
    """``lax.scan`` of ``step(state, x, y) -> (state', ŷ)`` over the rows of (X, Y); a row not
    marked ``valid`` (the padding of a stream's last chunk) leaves the state as it is and
    gives ŷ = 0, by a branch that skips the step's work (a ``cond`` whose predicate is not
    batched runs one branch, also under ``vmap``)."""

    def body(s, xyv):
        x, y, v = xyv
        return jax.lax.cond(v, lambda s: step(s, x, y), lambda s: (s, jnp.zeros_like(y)), s)

    return jax.lax.scan(body, state, (X, Y, valid))


@jax.jit
def fit_chunk(
    state: LWPRState, X: jax.Array, Y: jax.Array, valid: jax.Array
) -> tuple[LWPRState, jax.Array]:
    """One ``lax.scan`` of :func:`update` over the rows of (X, Y) marked ``valid``
    (`scan_valid`)."""
    return scan_valid(update_impl, state, X, Y, valid)


@functools.partial(jax.jit, static_argnames=("output",))
def add_rf(
    state: LWPRState,
    x: jax.Array,
    value: jax.Array,
    slope: jax.Array | None = None,
    *,
    output: int = 0,
) -> LWPRState:
    """Create one RF at x for ``output`` holding a given local model (docs/algorithm.md §3.3, §9).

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
    rf = make_rf(
        cfg, p, xn, p.init_M, p.init_D, p.init_alpha, b, min(2, cfg.n_in), slope=g
    )
    O = cfg.n_out
    rfs = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (O,) + jnp.shape(a)), rf)
    do = jnp.arange(O) == output
    store, written, refused = create_prune.write_new(cfg, state.store, state.rfs.active, rfs, do)
    state = state._replace(store=store, n_refused=state.n_refused + refused.astype(jnp.int32),
                           search=search_lib.invalidate(state.search))
    return create_prune.count_rejected(state, do, written, refused)
