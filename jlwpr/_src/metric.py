"""The distance-metric step of one RF: the gradient and curvature of the LWPR cost with respect
to the Cholesky factor M, the step through the metric optimizer, D := MᵀM and the memory terms
(docs/algorithm.md §3.2c). The optimizers themselves are in `metric_rules`."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import metric_rules
from .config import LWPRConfig
from .params import LWPRParams
from .rf import RFState


class MetricGradient(NamedTuple):
    """The derivatives of one sample's cost with respect to M (docs/algorithm.md §3.2c)."""

    grad: jax.Array  #: ∂J/∂M, metric-shaped.
    curv: jax.Array  #: ∂²J/∂M² (zero without IDBD), metric-shaped.
    T: jax.Array  #: () transient multiplier min(1, (sum_e2 / E)⁴).
    ok: jax.Array  #: (R,) the directions whose memory terms update.
    h: jax.Array  #: () leverage w Σ s²/SSs2 of the sample.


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
) -> MetricGradient:
    """Gradient dJ/dM, curvature d²J/dM², transient multiplier and gates (docs/algorithm.md §3.2c).

    Uses the post-update statistics of ``rf`` and the post-update projections ``s``; the
    whole step is gated by ``ok[0]``.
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
    dwdM, dJ2dM, ddwdMdM, ddJ2dMdM = dist_derivatives(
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
    return MetricGradient(grad=grad, curv=curv, T=T, ok=ok, h=h)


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
    """Gradient step on M through the metric optimizer, D := MᵀM, memory terms H, r (docs/algorithm.md §3.2c).

    Gated by n_data₁(1 − λ₁) > 0.1; the memory terms only for directions with
    n_data_j(1 − λ₁) > 0.1 (the reference uses λ₁ for every j).
    """
    g = metric_gradient(cfg, params, rf, x, w, dwdq, ddwdqdq, e_cv, e, s)
    T, ok, h = g.T, g.ok, g.h
    tx = metric_rules.metric_optimizer_for(cfg, params)
    upd, opt = tx.update(g.grad, rf.opt, rf.M, transient=T, curvature=g.curv)
    if not cfg.diag_only:
        upd = jnp.triu(upd)
    M = rf.M + upd
    D = metric_to_D(M, cfg.diag_only)
    coef = w / (1.0 - h)
    H = jnp.where(ok, rf.lam * rf.H + coef * s * e_cv * T, rf.H)
    r = jnp.where(ok, rf.lam * rf.r + coef * w * e_cv * e_cv * s * s * T, rf.r)
    new = rf._replace(M=M, D=D, opt=opt, H=H, r=r)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(ok[0], a, b), new, rf)


def dist_derivatives(
    M: jax.Array,
    D: jax.Array,
    dx: jax.Array,
    dwdq: jax.Array,
    ddwdqdq: jax.Array,
    penalty: jax.Array,
    diag_only: bool,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Derivatives of w and of the penalty J2 = γ' Σ D_ij² with respect to M (docs/algorithm.md §3.2c).

    Full (upper-triangular, n ≤ m)::

        ∂q/∂M_nm = 2 dx_m (M dx)_n,      ∂w/∂M = w' ∂q/∂M,     ∂J2/∂M = 4γ' (M D)
        ∂²w/∂M_nm² = w'' (∂q/∂M_nm)² + 2 w' dx_m²
        ∂²J2/∂M_nm² = 4γ' (D_mm + Σ_i M_ni² + M_nm²)

    Diagonal: ∂q/∂M_nn = 2 M_nn dx_n², ∂J2/∂M_nn = 4γ' M_nn D_nn, ∂²J2/∂M_nn² = 2γ'(2D_nn + 4M_nn²).

    Args:
      M, D: metric-shaped; dx: (N,) x̂ − c; dwdq, ddwdqdq: scalars; penalty: γ' = γ/N.

    Returns:
      (∂w/∂M, ∂J2/∂M, ∂²w/∂M², ∂²J2/∂M²), metric-shaped (zero below the diagonal).
    """
    p2 = 2.0 * penalty
    if diag_only:
        aux = 2.0 * M
        dqdM = dx * dx * aux
        dwdM = dqdM * dwdq
        ddwdMdM = ddwdqdq * dqdM * dqdM + 2.0 * dwdq * dx * dx
        dJ2dM = p2 * D * aux
        ddJ2dMdM = p2 * (2.0 * D + aux * aux)
        return dwdM, dJ2dM, ddwdMdM, ddJ2dMdM
    n = M.shape[-1]
    triu = jnp.triu(jnp.ones((n, n), dtype=bool))
    Mdx = M @ dx
    dqdM = 2.0 * Mdx[:, None] * dx[None, :]
    dwdM = dqdM * dwdq
    ddwdMdM = ddwdqdq * dqdM * dqdM + 2.0 * dwdq * (dx * dx)[None, :]
    dJ2dM = 2.0 * p2 * (M @ D)
    rowsq = jnp.sum(M * M, axis=1)
    ddJ2dMdM = 2.0 * p2 * (jnp.diag(D)[None, :] + rowsq[:, None] + M * M)
    z = jnp.zeros_like(M)
    return (
        jnp.where(triu, dwdM, z),
        jnp.where(triu, dJ2dM, z),
        jnp.where(triu, ddwdMdM, z),
        jnp.where(triu, ddJ2dMdM, z),
    )


def metric_to_D(M: jax.Array, diag_only: bool) -> jax.Array:
    """D = MᵀM (diagonal: D_nn = M_nn²)."""
    return M * M if diag_only else M.T @ M
