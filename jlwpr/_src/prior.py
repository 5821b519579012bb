"""Prior knowledge: receptive fields initialised from a known model (the paper's contribution).

Sun de la Cruz, Kulić, Owen (2011), eq. 8 and Fig. 1: where a query x* has no RF with activation
above w_gen, a new RF is created at x* whose local linear model is the first-order Taylor
expansion of the prior f̂ there, ŷ(x) = f̂(x*) + ∂f̂/∂x(x*) (x − x*); elsewhere the standard LWPR
prediction is used. The RF holds the Taylor model exactly (docs/algorithm.md §9: one PLS direction
along the gradient, statistics seeded with κ pseudo-samples) and its metric starts at init_D.

Alternatively (``mode="residual"``) the prior is a mean function and LWPR learns the residual
y − f̂(x); predictions are f̂(x) + LWPR(x).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from . import active as active_lib
from . import create_prune, grow, kernels
from . import search as search_lib
from .checks import as_input, as_sample, as_stream, check_cutoff
from .learner import Learner
from .predict import Prediction, predict_one, predict_store, slot_sums, weighted_mean
from .rf import make_rf
from .state import LWPRState
from .store import store_distances
from .update import scan_valid, update_impl, usable

Prior = Callable[[jax.Array], jax.Array]
MODES = ("taylor", "residual")
SEARCH_CUTOFF = 0.001  #: the least prediction cutoff at which the search's candidates suffice.
JACOBIANS = {"jacfwd": jax.jacfwd, "jacrev": jax.jacrev}


def _prior_value(prior: Prior, x: jax.Array, n_out: int) -> jax.Array:
    y = jnp.asarray(prior(x))
    if y.shape != (n_out,):
        raise ValueError(f"the prior must map x ({x.shape[0]},) to y ({n_out},), got {y.shape}.")
    return y.astype(x.dtype)


def create_from_prior(
    state: LWPRState,
    x: jax.Array,
    prior: Prior,
    jacobian: str = "jacfwd",
    allow: jax.Array | bool = True,
) -> LWPRState:
    """Create, for every output whose w_max ≤ w_gen at x, an RF holding the prior's Taylor model.

    Intercept b = f̂(x)/norm_out and slope g_j = ∂f̂/∂x_j(x) · norm_in_j / norm_out (docs/algorithm.md §9), the
    Jacobian computed by ``jax.jacfwd`` or ``jax.jacrev`` only when some output creates an RF.
    The RF is trustworthy from birth (it predicts the prior's model, which needs no data); its
    metric is init_D with learning rates init_alpha. A full output refuses and counts it
    (``n_refused``); where f̂ or its Jacobian is not finite at x the RF is rejected and counted
    in ``n_rejected`` (it would make every later prediction of its output NaN).

    Args:
      state: the model; its ``params.kappa`` is the prior's pseudo-count κ > 0: the RF's
        statistics are seeded as if κ samples at weight 1 had produced it, so a real sample
        moves it by about 1/(κ + 1).
      x: (n_in,) raw input; prior: x -> y, (n_in,) -> (n_out,).
      jacobian: ``"jacfwd"`` or ``"jacrev"`` (static).
      allow: create only where this is true (e.g. the sample is finite).

    Returns:
      The new state.
    """
    xn = x / state.params.norm_in
    qmin = jnp.min(store_distances(state.config, state.store, xn), axis=1)
    return _create(state, x, xn, qmin, prior, jacobian, allow)[0]


def _create(state, x, xn, qmin, prior, jacobian, allow):
    """`create_from_prior` given each output's smallest distance ``qmin`` (n_out,) at x̂ = ``xn``.

    w_max = w(q_min) (w is decreasing in q). Returns (state', slot, written, b): each output's
    new slot (n_out,), whether it was written, and the new RFs' normalised intercepts b, their
    prediction at x̂ (the RF is centred there: its distance is 0 and its weight 1). The search
    index keeps following the store (its boxes widen to hold the new RFs).
    """
    cfg, p = state.config, state.params
    ok = jnp.isfinite(qmin)
    w_max = jnp.where(ok, kernels.kernel(jnp.where(ok, qmin, 0.0), cfg.kernel)[0], 0.0)
    do = (w_max <= p.w_gen) & allow

    def taylor(x):
        value = _prior_value(prior, x, cfg.n_out)
        return value, JACOBIANS[jacobian](lambda z: _prior_value(prior, z, cfg.n_out))(x)

    def skip(x):
        return jnp.zeros(cfg.n_out, x.dtype), jnp.zeros((cfg.n_out, cfg.n_in), x.dtype)

    value, jac = jax.lax.cond(jnp.any(do), taylor, skip, x)
    b = value / p.norm_out
    g = jac * p.norm_in[None, :] / p.norm_out[:, None]
    rfs = jax.vmap(
        lambda bb, gg: make_rf(
            cfg, p, xn, p.init_M, p.init_D, p.init_alpha, bb, 1, slope=gg
        )
    )(b, g)
    active = state.rfs.active
    store, written, refused = create_prune.write_new(cfg, state.store, active, rfs, do)
    slot, _ = active_lib.first_free(active)
    state = state._replace(store=store, n_refused=state.n_refused + refused.astype(jnp.int32),
                           search=search_lib.note_rows(
                               cfg, state.search, slot + jnp.arange(cfg.n_out) * cfg.capacity,
                               written, rfs.c, rfs.D) if cfg.uses_search else state.search)
    state = create_prune.count_rejected(state, do, written, refused)
    return state, slot, written, b


def _at_new(q: jax.Array, slot: jax.Array, written: jax.Array) -> jax.Array:
    """The (n_out, K) distances ``q`` with the slots just written at x̂ at 0 (the new RFs are
    centred there)."""
    new = written[:, None] & (jnp.arange(q.shape[1])[None, :] == slot[:, None])
    return jnp.where(new, jnp.zeros((), q.dtype), q)


def _searched(state: LWPRState, xn: jax.Array, ok: jax.Array, exact: Any, full: Any):
    """``exact(cand)`` from the search's candidates at x̂ where they are exact (every RF that
    can have w > min(0.001, 0.1 w_gen, w_prune) there), else ``full()`` over all slots; the
    cache advances where ``ok``. Returns (state', out)."""
    new, cand = search_lib.candidates(state.config, state.params, state.store, state.search, xn)
    out = jax.lax.cond(cand.exact, lambda _: exact(cand), lambda _: full(), None)
    new = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), new, state.search)
    return state._replace(search=new), out


def with_prior(
    learner: Learner | None,
    prior: Prior | None,
    *,
    mode: str = "taylor",
    jacobian: str = "jacfwd",
    fixed_sizes: bool = False,
) -> Learner:
    """The learner, started from a prior model f̂ (paper eq. 8, Fig. 1) or learning its residual.

    ``mode="taylor"`` (the paper): ``predict`` creates, per output where no RF has w > w_gen,
    an RF at x holding f̂'s first-order Taylor model (seeded with κ = ``params.kappa``
    pseudo-samples), then predicts as LWPR (docs/algorithm.md §4), returning the new state. ``update``
    creates such an RF for a training sample that would create one (instead of the reference's
    ŷ/template rule), then updates as usual; unlike the reference, the creating sample then
    also trains the new RF (at weight 1 against the prior's κ).

    ``mode="residual"``: LWPR learns y − f̂(x) with the standard rules; ``predict`` returns
    f̂(x) + LWPR(x) and leaves the state unchanged.

    ``prior=None`` gives plain LWPR with this learner's default cutoff (0).

    Args:
      learner: the LWPR learner (`jlwpr.lwpr`), whose ``init`` the result keeps; None where
        the models come from elsewhere (e.g. built outside a traced function that builds the
        learner from a traced prior): the result's ``init`` then refuses.
      prior: a pure JAX function x -> y, (n_in,) -> (n_out,), or None.
      mode: ``"taylor"`` or ``"residual"``.
      jacobian: ``"jacfwd"`` (default) or ``"jacrev"`` for the Taylor slope.
      fixed_sizes: inside ``jit``/``vmap``/``scan``, run at the state's sizes and count what
        does not fit (``n_refused``, ``n_saturated``, ``n_capped``), for a caller that grows
        the model between its traced chunks itself (`jlwpr.growth.run_growing`, as the closed loop
        does). By default a traced ``update``, ``fit`` or creating ``predict`` needs the
        model at its ceilings and refuses one below them, as `jlwpr.update` does
        (`grow.check_traced`): it could not grow as the eager call does.

    Returns:
      A :class:`Learner` whose ``predict(state, x, *, cutoff=0.0, conf=False)`` takes one
      query (n_in,). Its functions compile once per prior function (it is static) and size.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if jacobian not in JACOBIANS:
        raise ValueError(f"jacobian must be one of {tuple(JACOBIANS)}, got {jacobian!r}")
    if prior is not None and not callable(prior):
        raise ValueError("prior must be a callable x -> y or None")
    if not isinstance(fixed_sizes, bool):
        raise ValueError(f"fixed_sizes must be True or False, got {fixed_sizes!r}")
    static = dict(prior=prior, mode=mode, jacobian=jacobian)
    creates = prior is not None and mode == "taylor"  # a prediction may create RFs

    def traced(state: LWPRState, caller: str, *trees: Any, allocates: bool = False) -> bool:
        """Whether the call is traced; a traced one is refused where it could not grow as
        the eager call does (unless ``fixed_sizes``)."""
        if not grow.is_traced(state, *trees):
            return False
        if not fixed_sizes:
            grow.check_traced(state, caller, allocates=allocates)
        return True

    def predict(state: LWPRState, x: Any, *, cutoff: Any = 0.0, conf: bool = False):
        # the search's candidates hold every RF with w > 0.001 (and every one that decides a
        # creation): a prediction may use them when its cutoff is known to be at least that
        check_cutoff(cutoff)
        search = (state.config.uses_search and not grow.is_traced(cutoff)
                  and float(cutoff) >= SEARCH_CUTOFF)

        def run(s):
            return _predict(s, x, cutoff, conf=conf, search=search, **static)

        if not creates or traced(state, "the prior learner's predict", x, cutoff):
            return run(state)
        return grow.run_growing(run, state)

    def update(state: LWPRState, x: Any, y: Any) -> tuple[LWPRState, jax.Array]:
        def run(s):
            return _update(s, x, y, **static)

        if traced(state, "the prior learner's update", x, y):
            return run(state)
        return grow.run_growing(run, state)

    def fit(state: LWPRState, X: Any, Y: Any, *, chunk: int = grow.DEFAULT_CHUNK):
        X, Y = as_stream(state.config, X, Y, state.params.w_gen.dtype)

        def chunk_fn(s, xs, ys, v):
            return _fit_chunk(s, xs, ys, v, **static)

        if traced(state, "the prior learner's fit", X, Y, allocates=True):
            if not fixed_sizes:
                state = grow.at_limits(state)
            return chunk_fn(state, X, Y, jnp.ones(X.shape[0], bool))
        return grow.fit_chunked(chunk_fn, state, X, Y, grow.check_chunk(chunk))

    def no_init(*args: Any, **kwargs: Any) -> LWPRState:
        raise ValueError("this learner was built without a base learner: "
                         "use with_prior(jlwpr.lwpr(...), prior) to initialise models")

    init = no_init if learner is None else learner.init
    return Learner(init=init, update=update, fit=fit, predict=predict)


# The prior, the mode and the Jacobian are static (one compilation per prior function); the
# state, with its hyperparameters (κ among them), is traced.
_STATIC = ("prior", "mode", "jacobian", "conf", "search")


def _predict_impl(state, x, cutoff, *, prior, mode, jacobian, conf, search):
    x = as_input(state.config, x, state.params.w_gen.dtype)
    if prior is None or mode == "residual":
        y, cf, w_max = predict_one(state, x, cutoff, False, conf=conf)
        if prior is not None:
            y = y + _prior_value(prior, x, state.config.n_out)
        return state, Prediction(y, cf, w_max)
    cfg, p = state.config, state.params
    xn = x / p.norm_in
    allow = jnp.all(jnp.isfinite(x))
    if conf or not cfg.linear_cache:
        # one distance pass serves the creation check and the prediction
        q = store_distances(cfg, state.store, xn)
        state, slot, written, _ = _create(state, x, xn, jnp.min(q, axis=1), prior, jacobian, allow)
        q = _at_new(q, slot, written)
        y, cf, w_max = predict_store(cfg, state.store, xn, cutoff, False, True, q)
        return state, Prediction(y * p.norm_out, cf * p.norm_out if conf else None, w_max)
    # one pass over the slots' linear models (all, or the search's candidates: with cutoff
    # ≥ 0.001 they hold every RF that contributes) serves the creation check and the
    # prediction; a new RF adds weight 1 and its intercept to its output's sums
    # (docs/algorithm.md §4, paper Fig. 1)
    store = state.store
    if search:
        state, (qmin, sw, swy) = _searched(
            state, xn, allow, lambda cand: slot_sums(cfg, store, xn, cutoff, cand.idx),
            lambda: slot_sums(cfg, store, xn, cutoff))
    else:
        qmin, sw, swy = slot_sums(cfg, store, xn, cutoff)
    state, _, made, b = _create(state, x, xn, qmin, prior, jacobian, allow)
    add = made & (cutoff < 1.0)
    sw = sw + add
    swy = swy + jnp.where(add, b, 0.0)
    ok = jnp.isfinite(qmin)
    w = jnp.where(ok, kernels.kernel(jnp.where(ok, qmin, 0.0), cfg.kernel)[0], 0.0)
    return state, Prediction(weighted_mean(sw, swy) * p.norm_out, None,
                             jnp.where(made, jnp.ones((), w.dtype), w))


def _update_impl(state, x, y, *, prior, mode, jacobian):
    cfg = state.config
    x, y = as_sample(cfg, x, y, state.params.w_gen.dtype)
    if prior is None:
        return update_impl(state, x, y)
    ok = usable(state.params, x, y)  # the update's own test: it skips a sample that fails it
    if mode == "taylor":
        # the creation check and the update both at x̂ when usable (a sample the update skips
        # creates nothing and the update sees x̂ = 0); the creation is this mode's, so the reference's
        # template rule never adds here
        xn = jnp.where(ok, x, 0.0) / state.params.norm_in
        if cfg.uses_search:  # the candidates serve the check and then the update's active set
            store = state.store
            state, qmin = _searched(state, xn, ok, lambda cand: jnp.min(cand.q, axis=1),
                                    lambda: jnp.min(store_distances(cfg, store, xn), axis=1))
            state = _create(state, x, xn, qmin, prior, jacobian, allow=ok)[0]
            return update_impl(state, x, y, add=False)
        # one distance pass serves the creation check and the update
        q = store_distances(cfg, state.store, xn)
        state, slot, written, _ = _create(state, x, xn, jnp.min(q, axis=1), prior, jacobian,
                                          allow=ok)
        q = _at_new(q, slot, written)
        return update_impl(state, x, y, q, add=False)
    # an output whose prior value is not finite cannot learn its residual from this sample:
    # it leaves the sample (counted in n_rejected), and the other outputs learn from it
    mean = _prior_value(prior, jnp.where(ok, x, 0.0), cfg.n_out)
    defined = jnp.isfinite(mean)
    state, yp = update_impl(state, x, jnp.where(defined, y - mean, 0.0), outputs=defined)
    return state, yp + mean


def _fit_chunk_impl(state, X, Y, valid, **static):
    return scan_valid(lambda s, x, y: _update_impl(s, x, y, **static), state, X, Y, valid)


_predict = jax.jit(_predict_impl, static_argnames=_STATIC)
_update = jax.jit(_update_impl, static_argnames=_STATIC[:3])
_fit_chunk = jax.jit(_fit_chunk_impl, static_argnames=_STATIC[:3])

