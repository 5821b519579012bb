"""Incremental PLS of one RF: the weighted means, the directions and their statistics, and
adding a direction (docs/algorithm.md §3.2a, b, d)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .config import LWPRConfig
from .params import LWPRParams
from .rf import RFState, project, used_directions


class Residuals(NamedTuple):
    """What the PLS step of one sample leaves for the metric step and the prediction."""

    e_cv: jax.Array  #: () leave-one-out (CV) residual of the stage used in prediction.
    e: jax.Array  #: () a-posteriori residual ŷ − ŷ_post.
    s: jax.Array  #: (R,) projections with the updated directions.
    yp: jax.Array  #: () the RF's a-posteriori prediction ŷ_post + β0.


def pls_step(
    cfg: LWPRConfig, rf: RFState, x: jax.Array, y: jax.Array, w: jax.Array
) -> tuple[RFState, Residuals]:
    """Weighted means and incremental PLS of one RF for (x̂, ŷ) at activation w
    (docs/algorithm.md §3.2a, b).

    (a) the means, with W̃ = λ₁ sum_w₁; (b) the directions with per-direction forgetting λ_j
    and the slower λ_slow = 0.9 + 0.1λ for U, the sufficient statistics, SSp and the errors.
    The last direction counts in the prediction only once n_data_R > 2N (`used_directions`).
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
    return rf, Residuals(e_cv=e_cv_R, e=e, s=s_new, yp=yp_post + beta0)


def advance_counters(cfg: LWPRConfig, params: LWPRParams, rf: RFState) -> RFState:
    """n_data_j := λ_j n_data_j + 1 and λ_j := τ λ_j + (1 − τ) λ_final for the live directions
    (docs/algorithm.md §3.2e)."""
    regmask = jnp.arange(cfg.max_reg) < rf.n_reg
    n_data = jnp.where(regmask, rf.lam * rf.n_data + 1.0, rf.n_data)
    tau = params.tau_lambda
    lam = jnp.where(regmask, tau * rf.lam + (1.0 - tau) * params.final_lambda, rf.lam)
    return rf._replace(n_data=n_data, lam=lam)


def check_add_projection(
    cfg: LWPRConfig, params: LWPRParams, rf: RFState
) -> tuple[RFState, jax.Array]:
    """Add PLS direction R+1 if the CV error of stage R fell enough (docs/algorithm.md §3.2d).

    Condition: R < min(N, R_max), MSE_R < add_threshold · MSE_{R−1}, n_data_R > 0.99 n_data₁,
    n_data_R (1 − λ_R) > 0.5, with MSE_j = sum_e_cv2_j / sum_w_j + 1e-10. For R = 1 (only for
    seeded RFs, the reference reads out of bounds) MSE₀ is taken as +inf. The new direction is
    u = p = e_{R+1}, SSs2 = init_S2, sum_w = 1e-10, λ = init_lambda, all else 0; SSp := 0.

    R_max is N, as in the reference; the RF's arrays hold ``cfg.max_reg`` directions.

    Returns:
      (rf', capped): ``capped`` is True where the condition holds but the arrays are full
      (R = ``cfg.max_reg``): below ``cfg.max_directions`` the signal to grow them
      (`jlwpr.growth.resize`), at that limit a direction withheld.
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
