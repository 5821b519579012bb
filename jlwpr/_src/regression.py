"""One receptive field's update: means, incremental PLS, metric, new directions (spec §3.2)."""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from . import metric as metric_lib
from .params import LWPRConfig, LWPRParams
from .state import RFState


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
    """Whether the last PLS direction enters predictions: n_data_R > 2N (spec §5.7).

    A seeded RF (spec §9) with a single direction uses it from birth.
    """
    last = jnp.maximum(rf.n_reg - 1, 0)
    return (rf.n_data[last] > 2 * n_in) | (rf.seeded & (rf.n_reg == 1))


def used_directions(rf: RFState, n_in: int) -> tuple[jax.Array, jax.Array]:
    """R' (directions used in prediction) and its (R,) mask."""
    r_used = rf.n_reg - jnp.where(last_trusted(rf, n_in), 0, 1)
    jr = jnp.arange(rf.beta.shape[-1])
    return r_used, jr < r_used


def linear_model(cfg: LWPRConfig, rf: RFState) -> jax.Array:
    """The RF's prediction as a linear model about its centre, cached in ``rf.lin`` (spec §4).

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


def update_rf(
    cfg: LWPRConfig,
    params: LWPRParams,
    rf: RFState,
    x: jax.Array,
    y: jax.Array,
    w: jax.Array,
    dwdq: jax.Array,
    ddwdqdq: jax.Array,
) -> tuple[RFState, jax.Array]:
    """Update one RF with (x̂, ŷ) at activation w (spec §3.2 a–e, in the reference's order).

    (a) weighted means; (b) incremental PLS with per-direction forgetting λ_j and the slower
    λ_slow = 0.9 + 0.1λ for U, the sufficient statistics, SSp and the errors; (c) the distance
    metric (if ``update_D``) through the optax chain of :mod:`metric`; (d) adding a PLS
    direction; (e) the counters n_data_j and the λ schedule.

    Args:
      cfg, params: model configuration and hyperparameters.
      rf: one RF (no leading axes).
      x: (N,) normalised input x̂; y: normalised target ŷ.
      w, dwdq, ddwdqdq: activation and its q-derivatives at x̂.

    Returns:
      (rf', yp_rf, capped): the updated RF, its a-posteriori prediction ŷ_post + beta0, and
      whether it needed a PLS direction beyond ``cfg.max_reg`` (`check_add_projection`).
    """
    N, R = cfg.n_in, cfg.max_reg
    dt = x.dtype
    jr = jnp.arange(R)
    regmask = jr < rf.n_reg
    last = jnp.maximum(rf.n_reg - 1, 0)
    lam = rf.lam
    one = jnp.ones((), dt)

    # (a) means, with W̃ = λ₁ sum_w₁ (old sum_w₁)
    Wt = lam[0] * rf.sum_w[0]
    inv = one / (Wt + w)
    mean_x = (Wt * rf.mean_x + w * x) * inv
    xt = x - mean_x
    var_x = (Wt * rf.var_x + w * xt * xt) * inv
    beta0 = (Wt * rf.beta0 + w * y) * inv
    yt = y - beta0

    # (b) PLS: project with the old U, P, β
    s, Z = project(rf.U, rf.P, xt, regmask)
    e_cv = yt - jnp.cumsum(jnp.where(regmask, rf.beta * s, 0.0))
    sum_w = jnp.where(regmask, lam * rf.sum_w + w, rf.sum_w)
    t = jnp.concatenate([yt[None], e_cv[:-1]])
    lam_slow = 0.9 + 0.1 * lam
    SXY = lam_slow[:, None] * rf.SXresYres + (w * t)[:, None] * Z
    unorm2 = jnp.sum(SXY * SXY, axis=1)
    okU = unorm2 > 1e-24
    U = jnp.where(okU[:, None], SXY * jax.lax.rsqrt(jnp.where(okU, unorm2, one))[:, None], rf.U)
    ws = w * s
    SSs2 = lam * rf.SSs2 + ws * s
    SSYres = lam * rf.SSYres + t * ws
    SSXres = lam[:, None] * rf.SSXres + ws[:, None] * Z
    SSs2_safe = jnp.where(regmask, SSs2, one)
    beta = SSYres / SSs2_safe
    P = SSXres / SSs2_safe[:, None]
    m2 = regmask[:, None]
    SXY = jnp.where(m2, SXY, rf.SXresYres)
    U = jnp.where(m2, U, rf.U)
    SSs2 = jnp.where(regmask, SSs2, rf.SSs2)
    SSYres = jnp.where(regmask, SSYres, rf.SSYres)
    SSXres = jnp.where(m2, SSXres, rf.SSXres)
    beta = jnp.where(regmask, beta, rf.beta)
    P = jnp.where(m2, P, rf.P)
    SSp = lam[last] * rf.SSp + jnp.sum(jnp.where(regmask, ws * ws / SSs2_safe, 0.0))

    # re-project with the new U, P; the last direction counts only if n_data_R > 2N
    s_new, _ = project(U, P, xt, regmask)
    r_used, use = used_directions(rf, N)
    yp_post = jnp.sum(jnp.where(use, beta * s_new, 0.0))
    e_cv_R = jnp.where(r_used > 0, e_cv[jnp.maximum(r_used - 1, 0)], yt)
    e = yt - yp_post
    err_ok = rf.n_data[0] * (1.0 - lam[0]) > 0.1
    sum_e2 = jnp.where(err_ok, lam[last] * rf.sum_e2 + w * e * e, rf.sum_e2)
    sum_e_cv2 = jnp.where(err_ok & regmask, lam * rf.sum_e_cv2 + w * e_cv * e_cv, rf.sum_e_cv2)
    trustworthy = rf.trustworthy | (rf.n_data[0] > 2 * N)
    yp_rf = yp_post + beta0

    rf = rf._replace(
        mean_x=mean_x,
        var_x=var_x,
        beta0=beta0,
        U=U,
        P=P,
        beta=beta,
        SXresYres=SXY,
        SSXres=SSXres,
        SSs2=SSs2,
        SSYres=SSYres,
        sum_w=sum_w,
        SSp=SSp,
        sum_e2=sum_e2,
        sum_e_cv2=sum_e_cv2,
        trustworthy=trustworthy,
    )

    # (c) distance metric
    if cfg.update_D:
        rf = update_metric(cfg, params, rf, x, w, dwdq, ddwdqdq, e_cv_R, e, s_new)

    # (d) add a PLS direction, (e) counters
    rf, capped = check_add_projection(cfg, params, rf)
    regmask = jr < rf.n_reg
    n_data = jnp.where(regmask, rf.lam * rf.n_data + 1.0, rf.n_data)
    tau = params.tau_lambda
    lam = jnp.where(regmask, tau * rf.lam + (1.0 - tau) * params.final_lambda, rf.lam)
    rf = rf._replace(n_data=n_data, lam=lam)
    if cfg.linear_cache:
        rf = rf._replace(lin=linear_model(cfg, rf))
    return rf, yp_rf, capped


def metric_gradient(
    cfg: LWPRConfig,
    params: LWPRParams,
    rf: RFState,
    x: jax.Array,
    w: jax.Array,
    dwdq: jax.Array,
    ddwdqdq: jax.Array,
    e_cv: jax.Array,
    e: jax.Array,
    s: jax.Array,
) -> dict[str, Any]:
    """Gradient dJ/dM, curvature d²J/dM², transient multiplier and memory terms (spec §3.2c).

    Uses the post-update statistics of ``rf`` and the post-update projections ``s``.

    Returns:
      A dict with ``grad``, ``curv`` (metric-shaped), ``T``, ``ok`` ((R,) gate per direction),
      ``ok1`` (the whole step's gate), ``h``, ``dJ1dw``, ``dwdM``, ``dJ2dM``.
    """
    N, R = cfg.n_in, cfg.max_reg
    dt = x.dtype
    jr = jnp.arange(R)
    regmask = jr < rf.n_reg
    last = jnp.maximum(rf.n_reg - 1, 0)
    one = jnp.ones((), dt)
    ok = regmask & (rf.n_data * (1.0 - rf.lam[0]) > 0.1)
    SSs2 = jnp.where(regmask, rf.SSs2, one)
    gp = params.penalty / N
    h = w * jnp.sum(jnp.where(ok, s * s / SSs2, 0.0))
    W = rf.sum_w[0]
    iE = jnp.where(
        rf.n_reg == 1, 0, jnp.where(rf.n_data[last] > 2 * N, last, jnp.maximum(last - 1, 0))
    )
    E = rf.sum_e_cv2[iE]
    T = jnp.minimum(one, (rf.sum_e2 / (E + 1e-10)) ** 4)
    Ps = jnp.where(ok, s / SSs2, 0.0)
    Pse = e * Ps
    e_cv2 = e_cv * e_cv
    dJ1dw = (-E / W + e_cv2 - jnp.sum(2.0 * Pse * rf.H + 2.0 * Ps * Ps * rf.r)) / W
    dx = x - rf.c
    dwdM, dJ2dM, ddwdMdM, ddJ2dMdM = metric_lib.dist_derivatives(
        rf.M, rf.D, dx, dwdq, ddwdqdq, gp, cfg.diag_only
    )
    wW = w / W
    grad = wW * dJ2dM + dJ1dw * dwdM
    if cfg.meta:
        sPse = jnp.sum(s * Pse)
        ddJ1dwdw = (
            2.0 * (e * e * h / w - e_cv2 / W)
            + E / (W * W)
            + jnp.sum(4.0 * (Pse / W + Ps * sPse) * rf.H)
        ) / W
        curv = wW * ddJ2dMdM + ddwdMdM * dJ1dw + dwdM * dwdM * ddJ1dwdw
    else:
        curv = jnp.zeros_like(grad)
    return dict(
        grad=grad, curv=curv, T=T, ok=ok, ok1=ok[0], h=h, dJ1dw=dJ1dw, dwdM=dwdM, dJ2dM=dJ2dM
    )


def update_metric(
    cfg: LWPRConfig,
    params: LWPRParams,
    rf: RFState,
    x: jax.Array,
    w: jax.Array,
    dwdq: jax.Array,
    ddwdqdq: jax.Array,
    e_cv: jax.Array,
    e: jax.Array,
    s: jax.Array,
) -> RFState:
    """Gradient step on M through the metric optimizer, D := MᵀM, memory terms H, r (spec §3.2c).

    Gated by n_data₁(1 − λ₁) > 0.1; the memory terms only for directions with
    n_data_j(1 − λ₁) > 0.1 (the reference uses λ₁ for every j).
    """
    g = metric_gradient(cfg, params, rf, x, w, dwdq, ddwdqdq, e_cv, e, s)
    T, ok, h = g["T"], g["ok"], g["h"]
    tx = metric_lib.metric_optimizer_for(cfg, params)
    upd, opt = tx.update(g["grad"], rf.opt, rf.M, transient=T, curvature=g["curv"])
    if not cfg.diag_only:
        upd = jnp.triu(upd)
    M = rf.M + upd
    D = metric_lib.metric_to_D(M, cfg.diag_only)
    coef = w / (1.0 - h)
    H = jnp.where(ok, rf.lam * rf.H + coef * s * e_cv * T, rf.H)
    r = jnp.where(ok, rf.lam * rf.r + coef * w * e_cv * e_cv * s * s * T, rf.r)
    new = rf._replace(M=M, D=D, opt=opt, H=H, r=r)
    ok1 = g["ok1"]
    return jax.tree_util.tree_map(lambda a, b: jnp.where(ok1, a, b), new, rf)


def check_add_projection(
    cfg: LWPRConfig, params: LWPRParams, rf: RFState
) -> tuple[RFState, jax.Array]:
    """Add PLS direction R+1 if the CV error of stage R fell enough (spec §3.2d).

    Condition: R < min(N, R_max), MSE_R < add_threshold · MSE_{R−1}, n_data_R > 0.99 n_data₁,
    n_data_R (1 − λ_R) > 0.5, with MSE_j = sum_e_cv2_j / sum_w_j + 1e-10. For R = 1 (only for
    seeded RFs, the reference reads out of bounds) MSE₀ is taken as +inf. The new direction is
    u = p = e_{R+1}, SSs2 = init_S2, sum_w = 1e-10, λ = init_lambda, all else 0; SSp := 0.

    R_max is N, as in the reference; the RF's arrays hold ``cfg.max_reg`` directions.

    Returns:
      (rf', capped): ``capped`` is True where the condition holds but the arrays are full
      (R = ``cfg.max_reg``): below ``cfg.max_directions`` the signal to grow them
      (`jlwpr.resize`), at that limit a direction withheld.
    """
    N, R = cfg.n_in, cfg.max_reg
    if N < 2:
        return rf, jnp.zeros((), bool)
    dt = rf.beta0.dtype
    k = rf.n_reg  # index of the new direction
    last = jnp.maximum(k - 1, 0)
    prev = jnp.maximum(k - 2, 0)
    mse_r = rf.sum_e_cv2[last] / rf.sum_w[last] + 1e-10
    mse_r1 = jnp.where(k > 1, rf.sum_e_cv2[prev] / rf.sum_w[prev] + 1e-10, jnp.inf)
    want = (
        (k < N)
        & (mse_r < params.add_threshold * mse_r1)
        & (rf.n_data[last] > 0.99 * rf.n_data[0])
        & (rf.n_data[last] * (1.0 - rf.lam[last]) > 0.5)
    )
    add = want & (k < R)
    if R < 2:
        return rf, want
    kk = jnp.minimum(k, R - 1)
    sel = (jnp.arange(R) == kk) & add
    e_k = jax.nn.one_hot(kk, N, dtype=dt)
    zR = jnp.zeros((), dt)

    def put(a: jax.Array, v: Any) -> jax.Array:
        m = sel.reshape(sel.shape + (1,) * (a.ndim - 1))
        return jnp.where(m, jnp.asarray(v, dt), a)

    return rf._replace(
        n_reg=jnp.where(add, k + 1, k),
        U=put(rf.U, e_k[None, :]),
        P=put(rf.P, e_k[None, :]),
        SSs2=put(rf.SSs2, params.init_S2),
        sum_w=put(rf.sum_w, 1e-10),
        lam=put(rf.lam, params.init_lambda),
        n_data=put(rf.n_data, zR),
        beta=put(rf.beta, zR),
        SXresYres=put(rf.SXresYres, zR),
        SSXres=put(rf.SSXres, zR),
        SSYres=put(rf.SSYres, zR),
        sum_e_cv2=put(rf.sum_e_cv2, zR),
        H=put(rf.H, zR),
        r=put(rf.r, zR),
        SSp=jnp.where(add, zR, rf.SSp),
    ), want & ~add
