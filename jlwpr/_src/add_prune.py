"""Creating receptive fields (template rule, or a given linear model) and pruning (spec §3.3, §9)."""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from . import kernels
from . import metric as metric_lib
from .params import LWPRConfig, LWPRParams
from .regression import linear_model
from .state import RFState, RFStore, layout, put_rows


def tree_where(pred: jax.Array, a: Any, b: Any) -> Any:
    """Leafwise ``where(pred, a, b)`` with ``pred`` broadcast over each leaf's trailing axes."""

    def f(x: jax.Array, y: jax.Array) -> jax.Array:
        p = jnp.reshape(pred, jnp.shape(pred) + (1,) * (jnp.ndim(x) - jnp.ndim(pred)))
        return jnp.where(p, x, y)

    return jax.tree_util.tree_map(f, a, b)


def new_opt_state(
    cfg: LWPRConfig, params: LWPRParams, M: jax.Array, alpha: jax.Array | None
) -> Any:
    """Metric optimizer state of a new RF: b = log(α + 1e-10), h = 0 (reference rule), else init."""
    tx = metric_lib.metric_optimizer_for(cfg, params)
    st = tx.init(M)
    if alpha is not None and metric_lib.is_reference_state(st):
        rate = metric_lib.LWPRRateState(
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
    """A fresh RF holding a given local model (spec §3.3; spec §9 when ``slope`` is given).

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
        eye = jnp.eye(R, N, dtype=dt) * regmask[:, None]
        return _with_linear_model(
            cfg,
            RFState(
                active=jnp.asarray(True),
                n_reg=n_reg,
                trustworthy=jnp.asarray(False),
                seeded=jnp.asarray(False),
                c=centre,
                M=M,
                D=D,
                lin=jnp.zeros((cfg.lin_size,), dt),
                opt=opt,
                mean_x=jnp.zeros((N,), dt),
                var_x=jnp.zeros((N,), dt),
                beta0=jnp.asarray(beta0, dt),
                U=eye,
                P=eye,
                beta=zR,
                SXresYres=zRN,
                SSXres=zRN,
                SSs2=jnp.where(regmask, params.init_S2, 0.0).astype(dt),
                SSYres=zR,
                sum_w=jnp.where(regmask, 1e-10, 0.0).astype(dt),
                n_data=jnp.where(regmask, 1e-10, 0.0).astype(dt),
                lam=jnp.where(regmask, params.init_lambda, 0.0).astype(dt),
                sum_e_cv2=zR,
                sum_e2=jnp.zeros((), dt),
                SSp=jnp.zeros((), dt),
                H=zR,
                r=zR,
            ),
        )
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

    return _with_linear_model(
        cfg,
        RFState(
            active=jnp.asarray(True),
            n_reg=jnp.asarray(1, jnp.int32),
            trustworthy=jnp.asarray(True),
            seeded=jnp.asarray(True),
            c=centre,
            M=M,
            D=D,
            lin=jnp.zeros((cfg.lin_size,), dt),
            opt=opt,
            mean_x=centre,
            var_x=jnp.zeros((N,), dt),
            beta0=jnp.asarray(beta0, dt),
            U=row0(u),
            P=row0(u),
            beta=el0(gn),
            SXresYres=row0(g * kap),
            SSXres=row0(u * kap),
            SSs2=el0(kap),
            SSYres=el0(gn * kap),
            sum_w=el0(kap),
            n_data=el0(kap),
            lam=el0(params.init_lambda),
            sum_e_cv2=zR,
            sum_e2=jnp.zeros((), dt),
            SSp=jnp.zeros((), dt),
            H=zR,
            r=zR,
        ),
    )


def _with_linear_model(cfg: LWPRConfig, rf: RFState) -> RFState:
    """``rf`` with its linear model (``cfg.linear_cache``; else unchanged, ``lin`` empty)."""
    return rf._replace(lin=linear_model(cfg, rf)) if cfg.linear_cache else rf


def write_new(
    cfg: LWPRConfig, store: RFStore, active: jax.Array, rf: RFState, do: jax.Array
) -> tuple[RFStore, jax.Array, jax.Array]:
    """Write one new RF per output into that output's first free slot, where ``do`` (spec §8).

    Cost O(n_out · size of one RF). When an output's capacity is full nothing is overwritten and
    the RF is refused. An RF with any non-finite float (a NaN or infinite centre, intercept,
    slope or metric, e.g. from a prior or its Jacobian that is not finite at x) is rejected:
    not written (once written it would make every later prediction of its output NaN) and
    not counted as refused (more capacity would not help); `rejected` gives its count.

    Args:
      cfg: configuration.
      store: packed RFs (leading axis n_out · K_max).
      active: (n_out, K_max) live mask.
      rf: the new RFs, leading axis n_out.
      do: (n_out,) whether to create.

    Returns:
      (store', written, refused), the flags of shape (n_out,): written, and refused because
      the capacity was full (a non-finite RF where ``do`` is neither).
    """
    slot, has_free = kernels.first_free(active)
    rows = layout(cfg).pack(rf, store.f.dtype)
    finite = finite_rows(rows)
    written = do & has_free & finite
    g = slot + jnp.arange(cfg.n_out, dtype=jnp.int32) * cfg.capacity
    g = jnp.where(written, g, cfg.n_out * cfg.capacity)  # out of bounds: dropped
    return put_rows(store, g, rows, drop=True), written, do & ~has_free


def rejected(do: jax.Array, written: jax.Array, refused: jax.Array) -> jax.Array:
    """The int32 count (per output) of new RFs that `write_new` rejected as non-finite: due,
    not refused for capacity, and not written (for ``n_rejected``)."""
    return (do & ~written & ~refused).astype(jnp.int32)


def count_rejected(state: Any, do: jax.Array, written: jax.Array, refused: jax.Array) -> Any:
    """``state`` (an `LWPRState`) with `rejected` added to its ``n_rejected`` counter."""
    return state._replace(n_rejected=state.n_rejected + rejected(do, written, refused))


def finite_rows(rows: RFStore) -> jax.Array:
    """Whether every float of each packed RF row is finite, shape of the rows' leading axes."""
    ok = [jnp.all(jnp.isfinite(a), axis=-1) for a in (rows.f, rows.c, rows.D, rows.lin)]
    return functools.reduce(jnp.logical_and, ok)


def template_or_init(
    cfg: LWPRConfig,
    params: LWPRParams,
    tmpl: RFState,
    x: jax.Array,
    y: jax.Array,
    w_max: jax.Array,
) -> RFState:
    """The new RF of the reference's creation rule at x̂ (spec §3.3, §5.2).

    If w_max > 0.1 w_gen and the most active RF ``tmpl`` is trustworthy, copy its D, M, α and
    nReg and its beta0; otherwise D = init_D, M = init_M, α = init_alpha, beta0 = ŷ,
    R = 2 (1 if N = 1). (One output; ``tmpl`` without leading axes.)
    """
    use = (w_max > 0.1 * params.w_gen) & tmpl.trustworthy & tmpl.active
    M = jnp.where(use, tmpl.M, params.init_M)
    D = jnp.where(use, tmpl.D, params.init_D)
    n_reg = jnp.where(use, tmpl.n_reg, min(2, cfg.n_in))
    beta0 = jnp.where(use, tmpl.beta0, y)
    if metric_lib.is_reference_state(tmpl.opt):
        alpha = jnp.where(use, tmpl.opt[1].alpha, params.init_alpha)
        return make_rf(cfg, params, x, M, D, alpha, beta0, n_reg)
    return make_rf(cfg, params, x, M, D, None, beta0, n_reg)


def prune_index(
    cfg: LWPRConfig, D_max: jax.Array, D_sec: jax.Array, i_max: jax.Array, i_sec: jax.Array
) -> jax.Array:
    """Which of (i_max, i_sec), with metrics D_max, D_sec, to prune (spec §3.3).

    ``"narrower"`` (default, Matlab/doc): remove the larger trace(D); ``"wider"`` (C library):
    remove the smaller trace. Ties remove i_sec, as the C code does.
    """

    def tr(D: jax.Array) -> jax.Array:
        return jnp.sum(D, -1) if cfg.diag_only else jnp.trace(D, axis1=-2, axis2=-1)

    t_max, t_sec = tr(D_max), tr(D_sec)
    if cfg.prune == "narrower":
        return jnp.where(t_max > t_sec, i_max, i_sec)
    return jnp.where(t_max < t_sec, i_max, i_sec)
