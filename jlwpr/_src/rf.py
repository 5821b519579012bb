"""The receptive field: its record, its one constructor and the model it predicts with
(docs/algorithm.md §1, §3.3, §4, §9)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import metric_rules
from .config import LWPRConfig
from .params import LWPRParams


class RFState(NamedTuple):
    """Receptive fields of all outputs, stacked with leading axes (n_out, K_max).

    Per-RF shapes below omit the leading (n_out, K_max); N = n_in, R = max_reg; "metric" is (N,)
    for a diagonal metric and (N, N) (upper-triangular M) for a full one. PLS arrays are stored
    direction-major: row j of U is u_j.
    """

    active: jax.Array  #: () bool, slot holds a live RF.
    n_reg: jax.Array  #: () int32, number of live PLS directions R.
    trustworthy: jax.Array  #: () bool, sticky flag n_data₁ > 2N (or seeded by a given model).
    seeded: jax.Array  #: () bool, created from a given linear model (docs/algorithm.md §9).
    c: jax.Array  #: (N,) centre.
    M: jax.Array  #: metric, Cholesky factor of D.
    D: jax.Array  #: metric, distance metric D = MᵀM.
    lin: jax.Array  #: (N+1,) cached linear model (a, b): ŷ(x̂) = a + bᵀ(x̂ − c) (derived, §4);
    #: (0,) without ``linear_cache``.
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


def tree_where(pred: jax.Array, a: Any, b: Any) -> Any:
    """Leafwise ``where(pred, a, b)`` with ``pred`` broadcast over each leaf's trailing axes."""

    def f(x: jax.Array, y: jax.Array) -> jax.Array:
        p = jnp.reshape(pred, jnp.shape(pred) + (1,) * (jnp.ndim(x) - jnp.ndim(pred)))
        return jnp.where(p, x, y)

    return jax.tree_util.tree_map(f, a, b)


def finite_leaves(rf: Any, lead: int) -> jax.Array:
    """Whether every float of each RF in ``rf`` (an `RFState`, or any pytree, with ``lead``
    leading axes) is finite, shape of those axes."""
    ok = [jnp.all(jnp.isfinite(a), axis=tuple(range(lead, a.ndim)))
          for a in jax.tree_util.tree_leaves(rf) if jnp.issubdtype(a.dtype, jnp.floating)]
    return jnp.stack(ok).all(0)


def new_opt_state(
    cfg: LWPRConfig, params: LWPRParams, M: jax.Array, alpha: jax.Array | None
) -> Any:
    """Metric optimizer state of a new RF: b = log(α + 1e-10), h = 0 (reference rule), else init."""
    tx = metric_rules.metric_optimizer_for(cfg, params)
    st = tx.init(M)
    if alpha is not None and metric_rules.is_reference_state(st):
        rate = metric_rules.LWPRRateState(
            alpha=alpha, b=jnp.log(alpha + 1e-10), h=jnp.zeros_like(alpha)
        )
        st = (st[0], rate)
    return st


def make_rf(
    cfg: LWPRConfig,
    params: LWPRParams,
    centre: jax.Array,
    M: jax.Array,
    D: jax.Array,
    alpha: jax.Array | None,
    beta0: jax.Array,
    n_reg: jax.Array | int,
    slope: jax.Array | None = None,
    opt: Any = None,
) -> RFState:
    """A fresh RF holding a given local model (docs/algorithm.md §3.3; §9 when ``slope`` is given).

    Without ``slope`` (the reference's creation): centre c, metric (M, D, α), intercept beta0,
    ``n_reg`` directions u_j = p_j = e_j, SSs2_j = init_S2, sum_w_j = n_data_j = 1e-10,
    λ_j = init_lambda, all other statistics 0, mean_x = 0, not trustworthy.

    With ``slope`` g (normalised units) and pseudo-count κ: the RF predicts exactly
    ŷ(x̂) = beta0 + gᵀ(x̂ − c) from birth, by one PLS direction along the gradient
    (u₁ = p₁ = g/‖g‖, β₁ = ‖g‖; e₁ and β₁ = 0 when g = 0), mean_x = c, statistics seeded as
    if κ samples had produced the model (SSs2₁ = κ, SSYres₁ = ‖g‖κ, SSXres₁ = p₁κ,
    SXresYres₁ = gκ, sum_w₁ = n_data₁ = κ), R = 1, trustworthy and ``seeded`` from birth.

    Args:
      cfg, params: model configuration and hyperparameters.
      centre: (N,) c in normalised units.
      M, D, alpha: metric-shaped Cholesky factor, metric and learning rates (``alpha`` None for
        a custom metric optimizer's fresh state).
      beta0: intercept (normalised units).
      n_reg: number of PLS directions (ignored, = 1, with ``slope``).
      slope: optional (N,) gradient g of the given model (normalised units).
      opt: optional metric optimizer state (overrides the one built from ``alpha``).

    Returns:
      One RF (no leading axes), ``active`` set (with its linear model, ``cfg.linear_cache``).
    """
    N, R = cfg.n_in, cfg.max_reg
    dt = centre.dtype
    zR = jnp.zeros((R,), dt)
    zRN = jnp.zeros((R, N), dt)
    if opt is None:
        opt = new_opt_state(cfg, params, M, alpha)
    if slope is None:
        n_reg = jnp.minimum(jnp.asarray(n_reg, jnp.int32), R)
        regmask = jnp.arange(R) < n_reg
        U = jnp.eye(R, N, dtype=dt) * regmask[:, None]
        seeded, mean_x, beta, SXY, SSX, SSY = False, jnp.zeros((N,), dt), zR, zRN, zRN, zR
        SSs2 = jnp.where(regmask, params.init_S2, 0.0).astype(dt)
        sum_w = n_data = jnp.where(regmask, 1e-10, 0.0).astype(dt)
        lam = jnp.where(regmask, params.init_lambda, 0.0).astype(dt)
    else:
        g = jnp.asarray(slope, dt)
        kap = params.kappa.astype(dt)
        gn = jnp.sqrt(jnp.sum(g * g))
        nz = gn > 0
        u = jnp.where(nz, g / jnp.where(nz, gn, 1.0), jax.nn.one_hot(0, N, dtype=dt))
        first = jnp.arange(R) == 0

        def row0(v: jax.Array) -> jax.Array:
            return jnp.where(first[:, None], v[None, :], zRN)

        def el0(v: Any) -> jax.Array:
            return jnp.where(first, jnp.asarray(v, dt), zR)

        n_reg, seeded, mean_x, U = jnp.asarray(1, jnp.int32), True, centre, row0(u)
        beta, SXY, SSX, SSY = el0(gn), row0(g * kap), row0(u * kap), el0(gn * kap)
        SSs2 = sum_w = n_data = el0(kap)
        lam = el0(params.init_lambda)
    rf = RFState(
        active=jnp.asarray(True),
        n_reg=n_reg,
        trustworthy=jnp.asarray(seeded),
        seeded=jnp.asarray(seeded),
        c=centre,
        M=M,
        D=D,
        lin=jnp.zeros((cfg.lin_size,), dt),
        opt=opt,
        mean_x=mean_x,
        var_x=jnp.zeros((N,), dt),
        beta0=jnp.asarray(beta0, dt),
        U=U,
        P=U,
        beta=beta,
        SXresYres=SXY,
        SSXres=SSX,
        SSs2=SSs2,
        SSYres=SSY,
        sum_w=sum_w,
        n_data=n_data,
        lam=lam,
        sum_e_cv2=zR,
        sum_e2=jnp.zeros((), dt),
        SSp=jnp.zeros((), dt),
        H=zR,
        r=zR,
    )
    return _with_linear_model(cfg, rf)


def empty_rf(cfg: LWPRConfig, params: LWPRParams, dtype: Any) -> RFState:
    """One empty (inactive) slot: `make_rf` at the origin with no directions, metric 0 and the
    metric optimizer's initial state; no leading axes."""
    z = jnp.zeros(cfg.metric_shape, dtype)
    rf = make_rf(cfg, params, jnp.zeros((cfg.n_in,), dtype), z, z, None, 0.0, 0)
    return rf._replace(active=jnp.asarray(False))


def project(
    U: jax.Array, P: jax.Array, x: jax.Array, use: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """PLS projections by the z-recursion z₁ = x, s_j = u_jᵀ z_j, z_{j+1} = z_j − p_j s_j.

    Args:
      U, P: (R, N) directions and loadings; x: (N,); use: (R,) mask of directions to use
        (s_j = 0 and z unchanged for the others).

    Returns:
      (s, Z): (R,) projections and (R, N) residual inputs z_j.
    """
    z = x
    ss, zs = [], []
    for j in range(U.shape[0]):
        s_j = jnp.where(use[j], U[j] @ z, jnp.zeros((), x.dtype))
        zs.append(z)
        ss.append(s_j)
        z = z - P[j] * s_j
    return jnp.stack(ss), jnp.stack(zs)


def last_trusted(rf: RFState, n_in: int) -> jax.Array:
    """Whether the last PLS direction enters predictions: n_data_R > 2N (docs/algorithm.md §5.7).

    A seeded RF (docs/algorithm.md §9) with a single direction uses it from birth.
    """
    last = jnp.maximum(rf.n_reg - 1, 0)
    return (rf.n_data[last] > 2 * n_in) | (rf.seeded & (rf.n_reg == 1))


def used_directions(rf: RFState, n_in: int) -> tuple[jax.Array, jax.Array]:
    """R' (directions used in prediction) and its (R,) mask."""
    r_used = rf.n_reg - jnp.where(last_trusted(rf, n_in), 0, 1)
    jr = jnp.arange(rf.beta.shape[-1])
    return r_used, jr < r_used


def linear_model(cfg: LWPRConfig, rf: RFState) -> jax.Array:
    """The RF's prediction as a linear model about its centre, cached in ``rf.lin`` (docs/algorithm.md §4).

    ŷ_k(x̂) = β0 + Σ_{j≤R'} β_j s_j(x̂ − mean_x) is linear in x̂ (the z-recursion of
    :func:`project` is) and equals β0 at x̂ = mean_x, so ŷ_k(x̂) = a + bᵀ(x̂ − c) with b = ∇ŷ_k,
    the recursion run backwards (g_{R'+1} = 0, g_j = g_{j+1} + u_j (β_j − p_jᵀ g_{j+1}),
    b = g_1), and a = β0 + bᵀ(c − mean_x). About the centre, bᵀ(x̂ − c) is small wherever the
    RF's weight is not.

    Returns:
      (N+1,) the concatenation (a, b).
    """
    _, use = used_directions(rf, cfg.n_in)
    g = jnp.zeros_like(rf.c)
    for j in reversed(range(rf.beta.shape[-1])):
        g = jnp.where(use[j], g + rf.U[j] * (rf.beta[j] - rf.P[j] @ g), g)
    a = rf.beta0 + g @ (rf.c - rf.mean_x)
    return jnp.concatenate([a[None], g])


def _with_linear_model(cfg: LWPRConfig, rf: RFState) -> RFState:
    """``rf`` with its linear model (``cfg.linear_cache``; else unchanged, ``lin`` empty)."""
    return rf._replace(lin=linear_model(cfg, rf)) if cfg.linear_cache else rf


def with_linear_models(cfg: LWPRConfig, rfs: RFState) -> RFState:
    """``rfs`` (any leading axes) with every ``lin`` recomputed by :func:`linear_model` (with
    ``cfg.linear_cache``; else unchanged)."""
    if not cfg.linear_cache:
        return rfs
    lead = jnp.shape(rfs.c)[:-1]
    n = int(np.prod(lead))
    flat = jax.tree_util.tree_map(lambda a: a.reshape((n,) + a.shape[len(lead) :]), rfs)
    lin = jax.vmap(lambda rf: linear_model(cfg, rf))(flat)
    return rfs._replace(lin=lin.reshape(lead + lin.shape[-1:]))
