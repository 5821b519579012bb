"""The model update ``update(state, x, y)`` and ``fit`` over a stream (docs/algorithm.md §3)."""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import active as active_lib
from . import create_prune, grow, kernels, masks, metric, pls
from . import search as search_lib
from .checks import as_input, as_sample, as_stream, within_bound
from .config import LWPRConfig
from .params import LWPRParams
from .rf import RFState, finite_leaves, linear_model, make_rf, tree_where
from .state import LWPRState, Search
from .store import RFStore, layout, put_rows, take_rows


class Flags(NamedTuple):
    """Per-output events of one update, each (n_out,) bool, summed into the state's counters."""

    refused: jax.Array  #: an RF was due but the store was full.
    pruned: jax.Array  #: an RF was pruned.
    saturated: jax.Array  #: more RFs had w > 0.001 than the active set holds.
    capped: jax.Array  #: an updated RF needed a PLS direction beyond ``max_reg``.
    restored: jax.Array  #: (n_out,) int32: RF updates not kept, as they overflowed (`_kept`).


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
      x: (N,) normalised input; y: (n_out,) normalised targets ŷ; ok: accept the sample,
        () or per output (n_out,).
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
    ok = jnp.broadcast_to(ok, (O,))
    act, search = active_lib.find_active(cfg, params, store, x, jnp.any(ok), q, search)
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
        store, rest, rest_capped, rest_restored = _update_rest(
            cfg, params, store, x, y, jnp.repeat(ok, A - H) & (tail(w) > 0.001), tail(read),
            tail(write), (tail(w), tail(dwdq), tail(ddwdqdq)), jnp.repeat(jnp.arange(O), A - H))
    sub = lay.unpack(take_rows(store, head(read)))
    new, yp_rf, capped = _update_rows(cfg, params, sub, x, jnp.repeat(y, H),
                                      (head(w), head(dwdq), head(ddwdqdq)))
    upd, restored = _kept(jnp.repeat(ok, H) & (head(w) > 0.001), new)
    new = tree_where(upd, new, sub)
    sums = _weighted(upd & new.trustworthy, head(w), yp_rf, jnp.repeat(jnp.arange(O), H), O)
    capped = jnp.any((upd & capped).reshape(O, H), axis=1)
    restored = jnp.sum(restored.reshape(O, H), axis=1, dtype=jnp.int32)
    if H < A:
        sums = jax.tree_util.tree_map(jnp.add, sums, rest)
        capped = capped | rest_capped
        restored = restored + rest_restored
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
                  capped=capped, restored=restored)
    return store, yp, flags, search


def _kept(upd: jax.Array, new: RFState) -> tuple[jax.Array, jax.Array]:
    """(kept, restored): of the RFs ``upd`` to update, those whose updated rows kept finite
    accumulated squares, and those that did not (an overflow there would poison the RF for
    good: it keeps its state before the sample instead).

    The sums of squares Σw x² (``var_x``), Σw s² (``SSs2``) and Σw e² (``sum_e2``) are where a
    sample's magnitude accumulates first: the cross statistics are bounded by them
    (Cauchy-Schwarz), and the metric guards its own step (`metric_rules`). Checking these
    three, not every leaf, keeps the update's program small (a check of every leaf doubled
    its compile time and cost a quarter of the update rate).
    """
    finite = finite_leaves((new.var_x, new.SSs2, new.sum_e2), 1)
    return upd & finite, upd & ~finite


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
    not matter. Returns (store', (Σ w, Σ w ŷ_k) per output, capped per output, restored
    updates per output (`_kept`)).
    """
    lay = layout(cfg)
    B, O, n = cfg.active_block, cfg.n_out, read.shape[0]
    order = masks.first_n(upd[None, :], n)[0]
    order = jnp.concatenate([order, jnp.full((-n % B,), -1, jnp.int32)])
    oob = cfg.n_out * cfg.capacity + jnp.arange(B, dtype=jnp.int32)
    zero = jnp.zeros((O,), x.dtype)

    def body(carry):
        b, store, sw, swy, capped, restored = carry
        e = jax.lax.dynamic_slice(order, (b * B,), (B,))
        on = e >= 0
        e = jnp.maximum(e, 0)
        o = out[e]
        sub = lay.unpack(take_rows(store, read[e]))
        w = kern[0][e]
        new, yp_rf, cap = _update_rows(cfg, params, sub, x, y[o], tuple(k[e] for k in kern))
        on, bad = _kept(on, new)
        store = put_rows(store, jnp.where(on, write[e], oob), lay.pack(new, store.f.dtype),
                         drop=True)
        s = _weighted(on & new.trustworthy, w, yp_rf, o, O)
        each = o[:, None] == jnp.arange(O)[None, :]
        return (b + 1, store, sw + s[0], swy + s[1], capped | jnp.any(each & (on & cap)[:, None], 0),
                restored + jnp.sum(each & bad[:, None], 0, dtype=jnp.int32))

    count = jnp.sum(upd, dtype=jnp.int32)
    _, store, sw, swy, capped, restored = jax.lax.while_loop(
        lambda c: c[0] * B < count, body,
        (jnp.zeros((), jnp.int32), store, zero, zero, jnp.zeros((O,), bool),
         jnp.zeros((O,), jnp.int32)))
    return store, (sw, swy), capped, restored


def usable(params: LWPRParams, x: jax.Array, y: jax.Array) -> jax.Array:
    """Whether the raw sample (x, y) is one the learner may take: finite and, normalised,
    within `checks.sample_bound` (beyond it its squares would overflow the RF statistics)."""
    return within_bound(x / params.norm_in) & within_bound(y / params.norm_out)


def update_impl(
    state: LWPRState,
    x: Any,
    y: Any,
    q: jax.Array | None = None,
    add: bool = True,
    outputs: jax.Array | None = None,
) -> tuple[LWPRState, jax.Array]:
    """Un-jitted body of :func:`update` (``q``, ``add``: as in :func:`update_store`).

    ``outputs``: optional (n_out,) bool, the outputs that may learn from the sample (the
    prior learner's residual mode: not those whose prior value is not finite); the others
    leave it and count it in ``n_rejected``.
    """
    cfg, p = state.config, state.params
    x, y = as_sample(cfg, x, y, p.w_gen.dtype)
    ok = usable(p, x, y)
    xn = jnp.where(ok, x, 0.0) / p.norm_in
    yn = jnp.where(ok, y, 0.0) / p.norm_out
    each = ok if outputs is None else ok & outputs
    use_search = cfg.uses_search and q is None
    store, yp, fl, search = update_store(
        cfg, p, state.store, xn, yn, each, q, add, state.search if use_search else None
    )
    i32 = jnp.int32
    n_rejected = state.n_rejected + fl.restored
    if outputs is not None:
        n_rejected = n_rejected + (ok & ~outputs).astype(i32)
    state = state._replace(
        store=store,
        search=search if use_search else search_lib.invalidate(state.search),
        n_data=state.n_data + jnp.any(each).astype(i32),
        n_skipped=state.n_skipped + (~ok).astype(i32),
        n_refused=state.n_refused + fl.refused.astype(i32),
        n_pruned=state.n_pruned + fl.pruned.astype(i32),
        n_saturated=state.n_saturated + fl.saturated.astype(i32),
        n_capped=state.n_capped + fl.capped.astype(i32),
        n_rejected=n_rejected,
    )
    return state, yp * p.norm_out


def update(state: LWPRState, x: jax.Array, y: jax.Array) -> tuple[LWPRState, jax.Array]:
    """One LWPR update with the sample (x, y) (``lwpr_update``, docs/algorithm.md §3).

    Each output's RF set is updated independently. A sample with a non-finite entry in x or y
    is skipped and counted in ``n_skipped``; the state is otherwise unchanged. Called eagerly,
    the model grows when the update needs it (``docs/growth.md``). Inside ``jit``, ``vmap`` or
    ``scan`` it cannot grow, so it runs only on a model at its ceilings (a capacity given to
    `init`, allocated by `jlwpr.growth.at_limits`), where it gives the eager result; a model below
    them is refused while tracing (`grow.check_traced`).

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
        grow.check_traced(state, "jlwpr.update")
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
    allocated at those limits.

    A batch of models (a state whose leaves have a leading axis, e.g. ``jax.vmap(lambda p:
    jlwpr.init(n_in, n_out, params=p))(P)`` over stacked hyperparameters) fits eagerly too:
    one compiled, vmapped chunk for the batch, whose sizes grow together, so each model is
    the one its own `fit` gives (a hyperparameter sweep). Its active sets are then updated as
    one vectorised block, the search for them is off and the passes read every slot
    (``live_prefix`` off): under ``vmap`` each would cost every model the batch's largest
    work or every branch (results do not change).

    Inside ``jit`` or ``vmap`` sizes cannot change, so a traced `fit` runs at the model's
    ceilings: it resizes the model to them (`grow.at_limits`) and runs one scan, which gives
    the eager result. A model without a capacity ceiling is refused while tracing (it would
    stay at its allocation and refuse the RFs an eager fit keeps). The active set is updated
    as one vectorised block (``active_block=0``); the model returned keeps its own
    ``active_block``, so an eager update after a jitted `fit` takes its blocks again.

    Args:
      state: the model, or a batch of models (one leading axis).
      X: (T, n_in) inputs; Y: (T, n_out) targets ((T,) accepted for n_out = 1); a batch of
        models shares them.
      chunk: samples per compiled chunk (one compilation per chunk length and size; the last
        chunk is padded, and a shorter stream runs as one chunk padded to the next power of
        two: the padding rows are skipped).

    Returns:
      (state', Yp): the final model and the (T, n_out) a-posteriori predictions.
    """
    X, Y = as_stream(state.config, X, Y, state.params.w_gen.dtype)
    block = state.config.active_block
    if grow.is_traced(state, X, Y):  # perhaps under vmap: the active set in one update
        grow.check_traced(state, "jlwpr.fit", allocates=True)
        state = grow.resize(grow.at_limits(state), active_block=0)
        state, Yp = fit_chunk(state, X, Y, jnp.ones(X.shape[0], bool))
        return grow.resize(state, active_block=block), Yp  # how it ran, not what it is
    chunk = grow.check_chunk(chunk)
    batch = jnp.ndim(state.n_data)
    if batch == 0:
        return grow.fit_chunked(fit_chunk, state, X, Y, chunk)
    if batch > 1:
        raise ValueError(f"fit takes one model or a batch with one leading axis; this state's "
                         f"counters have {batch} batch axes")
    prefix = state.config.live_prefix
    state = grow.resize(state, active_block=0, search_size=0, live_prefix=False)
    state, Yp = grow.fit_chunked(_fit_batch_chunk, state, X, Y, chunk)
    return grow.resize(state, active_block=block, live_prefix=prefix), jnp.moveaxis(Yp, 1, 0)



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
    (`scan_valid`), at the state's sizes (what does not fit is counted)."""
    return scan_valid(update_impl, state, X, Y, valid)


#: `fit_chunk` of a batch of models (a leading axis) on a shared stream; its predictions
#: time-major, (rows, models, n_out), as `grow.fit_chunked` joins them.
_fit_batch_chunk = jax.jit(jax.vmap(fit_chunk, in_axes=(0, None, None, None), out_axes=(0, 1)))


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
