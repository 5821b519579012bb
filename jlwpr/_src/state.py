"""Model state: fixed-capacity stacked receptive fields with masks (spec §1, §8)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import metric as metric_lib
from .params import LWPRConfig, LWPRParams, check_params, make_config, make_params


class RFState(NamedTuple):
    """Receptive fields of all outputs, stacked with leading axes (n_out, K_max).

    Per-RF shapes below omit the leading (n_out, K_max); N = n_in, R = max_reg; "metric" is (N,)
    for a diagonal metric and (N, N) (upper-triangular M) for a full one. PLS arrays are stored
    direction-major: row j of U is u_j.
    """

    active: jax.Array  #: () bool, slot holds a live RF.
    n_reg: jax.Array  #: () int32, number of live PLS directions R.
    trustworthy: jax.Array  #: () bool, sticky flag n_data₁ > 2N (or seeded by a given model).
    seeded: jax.Array  #: () bool, created from a given linear model (spec §9).
    c: jax.Array  #: (N,) centre.
    M: jax.Array  #: metric, Cholesky factor of D.
    D: jax.Array  #: metric, distance metric D = MᵀM.
    opt: Any  #: metric optimizer state (reference: (EmptyState, LWPRRateState(alpha, b, h))).
    mean_x: jax.Array  #: (N,) weighted input mean.
    var_x: jax.Array  #: (N,) weighted input variance.
    beta0: jax.Array  #: () local intercept (weighted mean of ŷ).
    U: jax.Array  #: (R, N) PLS regression directions.
    P: jax.Array  #: (R, N) PLS input loadings.
    beta: jax.Array  #: (R,) PLS coefficients.
    SXresYres: jax.Array  #: (R, N) sufficient statistics of U.
    SSXres: jax.Array  #: (R, N) sufficient statistics of P.
    SSs2: jax.Array  #: (R,) Σ w s².
    SSYres: jax.Array  #: (R,) Σ w s t.
    sum_w: jax.Array  #: (R,) accumulated activation per direction.
    n_data: jax.Array  #: (R,) effective data count per direction.
    lam: jax.Array  #: (R,) forgetting factor per direction.
    sum_e_cv2: jax.Array  #: (R,) accumulated CV error per PLS stage.
    sum_e2: jax.Array  #: () accumulated non-CV error.
    SSp: jax.Array  #: () statistic of the confidence bounds.
    H: jax.Array  #: (R,) memory terms of the metric gradient.
    r: jax.Array  #: (R,) memory terms of the metric gradient.


class LWPRState(NamedTuple):
    """A whole LWPR model: RFs, hyperparameters, counters and the static config.

    ``config`` is a static pytree node (no leaves), so ``jit`` caches on it and ``vmap`` over a
    state with batched ``params`` (or counters/RFs) needs a single compilation.
    """

    rfs: RFState  #: stacked RFs, leading axes (n_out, K_max).
    params: LWPRParams  #: numeric hyperparameters (array leaves).
    n_data: jax.Array  #: () int32, accepted samples.
    n_skipped: jax.Array  #: () int32, samples skipped because x or y was not finite.
    n_refused: jax.Array  #: (n_out,) int32, RFs refused because the capacity was full.
    n_pruned: jax.Array  #: (n_out,) int32, pruned RFs.
    n_saturated: jax.Array  #: (n_out,) int32, updates whose active set was full (see deviations).
    config: LWPRConfig  #: static shapes and switches.


def empty_rfs(cfg: LWPRConfig, params: LWPRParams, dtype: Any) -> RFState:
    """All-empty RF slots of shape (n_out, K_max, ...) (every slot inactive)."""
    N, R, K, O = cfg.n_in, cfg.max_reg, cfg.capacity, cfg.n_out
    ms = cfg.metric_shape

    def z(*shape: int) -> jax.Array:
        return jnp.zeros((O, K, *shape), dtype)

    tx = metric_lib.metric_optimizer_for(cfg, params)
    opt1 = tx.init(jnp.zeros(ms, dtype))
    opt = jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(jnp.asarray(a), (O, K, *jnp.shape(a))), opt1
    )
    return RFState(
        active=jnp.zeros((O, K), bool),
        n_reg=jnp.zeros((O, K), jnp.int32),
        trustworthy=jnp.zeros((O, K), bool),
        seeded=jnp.zeros((O, K), bool),
        c=z(N),
        M=z(*ms),
        D=z(*ms),
        opt=opt,
        mean_x=z(N),
        var_x=z(N),
        beta0=z(),
        U=z(R, N),
        P=z(R, N),
        beta=z(R),
        SXresYres=z(R, N),
        SSXres=z(R, N),
        SSs2=z(R),
        SSYres=z(R),
        sum_w=z(R),
        n_data=z(R),
        lam=z(R),
        sum_e_cv2=z(R),
        sum_e2=z(),
        SSp=z(),
        H=z(R),
        r=z(R),
    )


def init(
    n_in: int,
    n_out: int = 1,
    *,
    capacity: int = 256,
    max_reg: int | None = None,
    diag_only: bool = True,
    meta: bool = False,
    update_D: bool = True,
    kernel: str = "gaussian",
    active_size: int = 64,
    prune: str = "narrower",
    metric_optimizer: Any = None,
    params: LWPRParams | None = None,
    dtype: Any = None,
    **hyper: Any,
) -> LWPRState:
    """Create an empty LWPR model (spec §2 defaults; spec §8 fixed-capacity layout).

    Args:
      n_in: input dimension N.
      n_out: number of outputs.
      capacity: K_max RF slots per output.
      max_reg: R_max PLS directions per RF (default N, as the reference).
      diag_only, meta, update_D, kernel: the reference's switches (spec §2).
      active_size: static top-k size of the active set visited by an update / prediction.
      prune: ``"narrower"`` (default; doc/Matlab) or ``"wider"`` (C library).
      metric_optimizer: None (reference rule) or ``params -> optax.GradientTransformation``.
      params: ready-made :class:`LWPRParams` (e.g. traced under ``vmap``); exclusive with
        ``**hyper``.
      dtype: float dtype of the state (default JAX's default float; float64 needs x64).
      **hyper: hyperparameters of spec §2 by their reference names (``init_D``, ``init_alpha``,
        ``w_gen``, ``w_prune``, ``penalty``, ``meta_rate``, ``init_lambda``, ``final_lambda``,
        ``tau_lambda``, ``init_S2``, ``add_threshold``, ``norm_in``, ``norm_out``).

    Returns:
      An :class:`LWPRState` with no RFs.

    Raises:
      ValueError: on invalid shapes, switches or hyperparameter values (before any tracing).
    """
    cfg = make_config(
        n_in,
        n_out,
        capacity=capacity,
        max_reg=max_reg,
        diag_only=diag_only,
        meta=meta,
        update_D=update_D,
        kernel=kernel,
        active_size=active_size,
        prune=prune,
        metric_optimizer=metric_optimizer,
    )
    if params is None:
        params = make_params(n_in, n_out, diag_only=diag_only, dtype=dtype, **hyper)
    else:
        if hyper:
            raise ValueError("pass either params= or hyperparameter keywords, not both")
        check_params(params, cfg)
        if dtype is not None:
            params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), params)
    dt = jnp.result_type(params.w_gen)
    zi = jnp.zeros((), jnp.int32)
    zo = jnp.zeros((n_out,), jnp.int32)
    return LWPRState(
        rfs=empty_rfs(cfg, params, dt),
        params=params,
        n_data=zi,
        n_skipped=zi,
        n_refused=zo,
        n_pruned=zo,
        n_saturated=zo,
        config=cfg,
    )


def num_rfs(state: LWPRState) -> jax.Array:
    """Number of live RFs per output, shape (..., n_out)."""
    return jnp.sum(state.rfs.active, axis=-1)
