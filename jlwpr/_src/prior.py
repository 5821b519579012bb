"""Prior knowledge: receptive fields initialised from a known model (the paper's contribution).

Sun de la Cruz, Kulić, Owen (2011), eq. 8 and Fig. 1: where a query x* has no RF with activation
above w_gen, a new RF is created at x* whose local linear model is the first-order Taylor
expansion of the prior f̂ there, ŷ(x) = f̂(x*) + ∂f̂/∂x(x*) (x − x*); elsewhere the standard LWPR
prediction is used. The RF holds the Taylor model exactly (spec `lwpr.md` §9: one PLS direction
along the gradient, statistics seeded with κ pseudo-samples) and its metric starts at init_D.

Alternatively (``mode="residual"``) the prior is a mean function and LWPR learns the residual
y − f̂(x); predictions are f̂(x) + LWPR(x).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import add_prune, grow, kernels
from . import search as search_lib
from .params import check_input_array
from .predict import _predict_one, predict_store, slot_sums, weighted_mean
from .state import LWPRState, store_distances
from .update import update_impl

Prior = Callable[[jax.Array], jax.Array]
MODES = ("taylor", "residual")
JACOBIANS = {"jacfwd": jax.jacfwd, "jacrev": jax.jacrev}


class PriorLearner(NamedTuple):
    """LWPR with a prior, as pure functions over an `LWPRState` (cf. optax's transformations).

    ``predict(state, x, cutoff=0.0) -> (y, state)``, ``update(state, x, y) -> (state, yp)`` and
    ``fit(state, X, Y) -> (state, Yp)``; all jitted, all per output independently. Called
    eagerly, the model grows as with `jlwpr.update` and `jlwpr.fit` (``fit`` in chunks); inside
    ``jit`` it keeps its sizes. They compile once per prior function (it is static) and size;
    the state and kappa are traced.
    """

    predict: Callable[..., tuple[jax.Array, LWPRState]]
    update: Callable[..., tuple[LWPRState, jax.Array]]
    fit: Callable[..., tuple[LWPRState, jax.Array]]
    prior: Prior | None
    mode: str


def _prior_value(prior: Prior, x: jax.Array, n_out: int) -> jax.Array:
    y = jnp.asarray(prior(x))
    if y.shape != (n_out,):
        raise ValueError(f"the prior must map x ({x.shape[0]},) to y ({n_out},), got {y.shape}.")
    return y.astype(x.dtype)


def create_from_prior(
    state: LWPRState,
    x: jax.Array,
    prior: Prior,
    kappa: jax.Array | float,
    jacobian: str = "jacfwd",
    allow: jax.Array | bool = True,
) -> LWPRState:
    """Create, for every output whose w_max ≤ w_gen at x, an RF holding the prior's Taylor model.

    Intercept b = f̂(x)/norm_out and slope g_j = ∂f̂/∂x_j(x) · norm_in_j / norm_out (spec §9), the
    Jacobian computed by ``jax.jacfwd`` or ``jax.jacrev`` only when some output creates an RF.
    The RF is trustworthy from birth (it predicts the prior's model, which needs no data); its
    metric is init_D with learning rates init_alpha. A full output refuses and counts it
    (``n_refused``); where f̂ or its Jacobian is not finite at x the RF is rejected and counted
    in ``n_rejected`` (it would make every later prediction of its output NaN).

    Args:
      state: the model; x: (n_in,) raw input; prior: x -> y, (n_in,) -> (n_out,).
      kappa: pseudo-count of the prior's model (> 0): the RF's statistics are seeded as if κ
        samples at weight 1 had produced it, so a real sample moves it by about 1/(κ + 1).
      jacobian: ``"jacfwd"`` or ``"jacrev"`` (static).
      allow: create only where this is true (e.g. the sample is finite).

    Returns:
      The new state.
    """
    xn = x / state.params.norm_in
    qmin = jnp.min(store_distances(state.config, state.store, xn), axis=1)
    return _create(state, x, xn, qmin, prior, kappa, jacobian, allow)[0]


def _create(state, x, xn, qmin, prior, kappa, jacobian, allow):
    """`create_from_prior` given each output's smallest distance ``qmin`` (n_out,) at x̂ = ``xn``.

    w_max = w(q_min) (w is decreasing in q). Returns (state', new, b): the (n_out, K) mask of the
    slots written and the new RFs' normalised intercepts b (n_out,), their prediction at x̂ (the
    RF is centred there: its distance is 0 and its weight 1).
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
    kappa = jnp.asarray(kappa, x.dtype)
    rfs = jax.vmap(
        lambda bb, gg: add_prune.make_rf(
            cfg, p, xn, p.init_M, p.init_D, p.init_alpha, bb, 1, slope=gg, kappa=kappa
        )
    )(b, g)
    active = state.rfs.active
    store, written, refused = add_prune.write_new(cfg, state.store, active, rfs, do)
    slot, _ = kernels.first_free(active)
    new = written[:, None] & (jnp.arange(cfg.capacity, dtype=jnp.int32)[None, :] == slot[:, None])
    state = state._replace(store=store, n_refused=state.n_refused + refused.astype(jnp.int32),
                           search=search_lib.invalidate(state.search))
    state = add_prune.count_rejected(state, do, written, refused)
    return state, new, b


def _as_input(state: LWPRState, x: Any) -> jax.Array:
    cfg = state.config
    check_input_array("x", x)
    x = jnp.asarray(x, state.params.w_gen.dtype)
    if x.shape != (cfg.n_in,):
        raise ValueError(f"x must have shape ({cfg.n_in},), got {x.shape}")
    return x


def prior_learner(
    prior: Prior | None,
    *,
    mode: str = "taylor",
    kappa: jax.Array | float = 1.0,
    jacobian: str = "jacfwd",
) -> PriorLearner:
    """LWPR that starts from a prior model f̂ (paper eq. 8, Fig. 1), or learns its residual.

    ``mode="taylor"`` (the paper): ``predict`` creates, per output where no RF has w > w_gen,
    an RF at x holding f̂'s first-order Taylor model, then predicts as LWPR (spec §4), returning
    the new state. ``update`` creates such an RF for a training sample that would create one
    (instead of the reference's ŷ/template rule), then updates as usual; unlike the reference,
    the creating sample then also trains the new RF (at weight 1 against the prior's κ).

    ``mode="residual"``: LWPR learns y − f̂(x) with the standard rules; ``predict`` returns
    f̂(x) + LWPR(x) and leaves the state unchanged.

    ``prior=None`` gives plain LWPR behind the same interface.

    Args:
      prior: a pure JAX function x -> y, (n_in,) -> (n_out,), or None.
      mode: ``"taylor"`` or ``"residual"``.
      kappa: the prior's strength in pseudo-samples (> 0; taylor mode). May be a traced value
        when the learner is built inside a transformed function (e.g. under ``jax.vmap``).
      jacobian: ``"jacfwd"`` (default) or ``"jacrev"`` for the Taylor slope.

    Returns:
      A :class:`PriorLearner` of jitted pure functions.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    if jacobian not in JACOBIANS:
        raise ValueError(f"jacobian must be one of {tuple(JACOBIANS)}, got {jacobian!r}")
    if prior is not None and not callable(prior):
        raise ValueError("prior must be a callable x -> y or None")
    if not isinstance(kappa, jax.core.Tracer):
        k = np.asarray(kappa)
        if k.ndim != 0 or not np.isfinite(k) or float(k) <= 0:
            raise ValueError(f"kappa must be a positive finite scalar, got {kappa}")

    static = dict(prior=prior, mode=mode, jacobian=jacobian)

    def predict(state: LWPRState, x: Any, cutoff: Any = 0.0) -> tuple[jax.Array, LWPRState]:
        if grow.is_traced(state, x, cutoff, kappa):
            return _predict(state, x, cutoff, kappa, **static)
        state, y = grow.run_growing(lambda s: _predict(s, x, cutoff, kappa, **static)[::-1], state)
        return y, state

    def update(state: LWPRState, x: Any, y: Any) -> tuple[LWPRState, jax.Array]:
        if grow.is_traced(state, x, y, kappa):
            return _update(state, x, y, kappa, **static)
        return grow.run_growing(lambda s: _update(s, x, y, kappa, **static), state)

    def fit(state: LWPRState, X: Any, Y: Any, *, chunk: int = grow.DEFAULT_CHUNK):
        return _fit(state, X, Y, kappa, chunk=chunk, **static)

    return PriorLearner(predict=predict, update=update, fit=fit, prior=prior, mode=mode)


# The prior, the mode and the Jacobian are static (one compilation per prior function); kappa and
# everything in the state are traced, so learners that differ only in them share a compilation.
_STATIC = ("prior", "mode", "jacobian")


def _predict_impl(state, x, cutoff, kappa, *, prior, mode, jacobian):
    x = _as_input(state, x)
    if prior is None or mode == "residual":
        y = _predict_one(state, x, cutoff, False, conf=False)[0]
        if prior is not None:
            y = y + _prior_value(prior, x, state.config.n_out)
        return y, state
    cfg, p = state.config, state.params
    xn = x / p.norm_in
    allow = jnp.all(jnp.isfinite(x))
    if not cfg.linear_cache:
        # one distance pass serves the creation check and the prediction
        q = store_distances(cfg, state.store, xn)
        state, new, _ = _create(state, x, xn, jnp.min(q, axis=1), prior, kappa, jacobian, allow)
        q = jnp.where(new, jnp.zeros((), q.dtype), q)
        return predict_store(cfg, state.store, xn, cutoff, False, True, q)[0] * p.norm_out, state
    # one pass over all slots' linear models serves the creation check and the prediction; a
    # new RF adds weight 1 and its intercept to its output's sums (spec §4, paper Fig. 1)
    qmin, sw, swy = slot_sums(cfg, state.store, xn, cutoff)
    state, new, b = _create(state, x, xn, qmin, prior, kappa, jacobian, allow)
    add = jnp.any(new, axis=1) & (cutoff < 1.0)
    sw = sw + add
    swy = swy + jnp.where(add, b, 0.0)
    return weighted_mean(sw, swy) * p.norm_out, state


def _update_impl(state, x, y, kappa, valid=True, *, prior, mode, jacobian):
    x = _as_input(state, x)
    check_input_array("y", y)
    y = jnp.asarray(y, x.dtype).reshape(state.config.n_out)
    if prior is None:
        return update_impl(state, x, y, valid=valid)
    finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y))
    if mode == "taylor":
        # one distance pass serves the creation check and the update (both at x̂ when finite;
        # a non-finite sample creates nothing and the update sees x̂ = 0)
        xn = jnp.where(finite, x, 0.0) / state.params.norm_in
        q = store_distances(state.config, state.store, xn)
        state, new, _ = _create(state, x, x / state.params.norm_in, jnp.min(q, axis=1), prior,
                                kappa, jacobian, allow=finite & valid)
        q = jnp.where(new, jnp.zeros((), q.dtype), q)
        # the creation above is this mode's: the reference's template rule never adds here
        return update_impl(state, x, y, q, add=False, valid=valid)
    mean = _prior_value(prior, jnp.where(finite, x, 0.0), state.config.n_out)
    state, yp = update_impl(state, x, y - mean, valid=valid)
    return state, yp + mean


def _fit_chunk_impl(state, X, Y, valid, kappa, **static):
    return jax.lax.scan(
        lambda s, xyv: _update_impl(s, *xyv[:2], kappa, xyv[2], **static), state, (X, Y, valid)
    )


_predict = jax.jit(_predict_impl, static_argnames=_STATIC)
_update = jax.jit(_update_impl, static_argnames=_STATIC)
_fit_chunk = jax.jit(_fit_chunk_impl, static_argnames=_STATIC)


def _fit(state, X, Y, kappa, *, chunk=grow.DEFAULT_CHUNK, **static):
    """`update` over a stream in compiled chunks, growing the model between them (as
    `jlwpr.fit`; inside ``jit``/``vmap``, one scan at the model's limits)."""
    dt = state.params.w_gen.dtype
    check_input_array("X", X)
    check_input_array("Y", Y)
    X, Y = jnp.asarray(X, dt), jnp.asarray(Y, dt)
    if Y.ndim == 1:
        Y = Y[:, None]

    def chunk_fn(s, xs, ys, v):
        return _fit_chunk(s, xs, ys, v, kappa, **static)

    if grow.is_traced(state, X, Y, kappa):
        return chunk_fn(grow.at_limits(state), X, Y, jnp.ones(X.shape[0], bool))
    return grow.fit_chunked(chunk_fn, state, X, Y, chunk)
