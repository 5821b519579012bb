"""The model update ``update(state, x, y)`` and ``fit`` over a stream (spec §3)."""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp

from . import add_prune
from . import kernels
from .params import LWPRConfig, LWPRParams
from .regression import update_rf
from .state import LWPRState, RFState


def update_output(
    cfg: LWPRConfig,
    params: LWPRParams,
    rfs: RFState,
    x: jax.Array,
    y: jax.Array,
    ok: jax.Array,
) -> tuple[RFState, jax.Array, jax.Array, jax.Array, jax.Array]:
    """One output's step ``lwpr_aux_update_one`` on its K_max slots (spec §3.1–§3.4).

    Activations of all slots (O(K·N) with a diagonal metric), then a static active set: the
    ``cfg.top_k`` most active slots are gathered, those with w > 0.001 are updated (vmapped),
    and scattered back; then at most one RF is added (if w_max ≤ w_gen) or one pruned (if
    w_sec > w_prune). Nothing changes where ``ok`` is False.

    Args:
      cfg, params: configuration and hyperparameters.
      rfs: this output's RFs (leading axis K).
      x: (N,) normalised input; y: normalised target ŷ; ok: accept the sample.

    Returns:
      (rfs', ŷ_p, refused, pruned, saturated): new RFs, the a-posteriori prediction
      (normalised), and three flags for the counters.
    """
    w, dw, ddw, _ = kernels.activations(rfs.c, rfs.D, rfs.active, x, cfg.diag_only, cfg.kernel)
    wk, idx = jax.lax.top_k(w, cfg.top_k)
    w_max, i_max, w_sec, i_sec = wk[0], idx[0], wk[1], idx[1]
    upd = ok & (wk > 0.001)
    sub = jax.tree_util.tree_map(lambda a: a[idx], rfs)
    new, yp_rf = jax.vmap(
        lambda rf, a, b, c: update_rf(cfg, params, rf, x, y, a, b, c)
    )(sub, wk, dw[idx], ddw[idx])
    new = add_prune.tree_where(upd, new, sub)
    rfs = jax.tree_util.tree_map(lambda a, b: a.at[idx].set(b), rfs, new)
    contrib = upd & new.trustworthy
    sw = jnp.sum(jnp.where(contrib, wk, 0.0))
    num = jnp.sum(jnp.where(contrib, wk * yp_rf, 0.0))
    yp = jnp.where(sw > 0, num / jnp.where(sw > 0, sw, 1.0), 0.0)
    saturated = ok & (wk[-1] > 0.001) & (cfg.top_k < cfg.capacity)

    # add (spec §3.3), else prune
    do_add = ok & (w_max <= params.w_gen)
    new_rf = add_prune.template_or_init(cfg, params, rfs, x, y, w_max, i_max)
    rfs, _, refused = add_prune.write_rf(rfs, new_rf, do_add)
    do_prune = ok & ~do_add & (w_sec > params.w_prune)
    victim = add_prune.prune_index(cfg, rfs, i_max, i_sec)
    rfs = rfs._replace(active=rfs.active.at[victim].set(rfs.active[victim] & ~do_prune))
    return rfs, yp, refused, do_prune, saturated


def _check_xy(cfg: LWPRConfig, x: jax.Array, y: jax.Array) -> None:
    if x.shape != (cfg.n_in,):
        raise ValueError(f"x must have shape ({cfg.n_in},), got {x.shape}")
    if y.shape != (cfg.n_out,):
        raise ValueError(f"y must have shape ({cfg.n_out},), got {y.shape}")


def update_impl(state: LWPRState, x: Any, y: Any) -> tuple[LWPRState, jax.Array]:
    """Un-jitted body of :func:`update`."""
    cfg, p = state.config, state.params
    dt = p.w_gen.dtype
    x = jnp.asarray(x, dt)
    y = jnp.asarray(y, dt)
    if y.ndim == 0 and cfg.n_out == 1:
        y = y[None]
    _check_xy(cfg, x, y)
    ok = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y))
    xn = jnp.where(ok, x, 0.0) / p.norm_in
    yn = jnp.where(ok, y, 0.0) / p.norm_out
    rfs, yp, refused, pruned, sat = jax.vmap(
        lambda r, yy: update_output(cfg, p, r, xn, yy, ok)
    )(state.rfs, yn)
    i32 = jnp.int32
    state = state._replace(
        rfs=rfs,
        n_data=state.n_data + ok.astype(i32),
        n_skipped=state.n_skipped + (~ok).astype(i32),
        n_refused=state.n_refused + refused.astype(i32),
        n_pruned=state.n_pruned + pruned.astype(i32),
        n_saturated=state.n_saturated + sat.astype(i32),
    )
    return state, yp * p.norm_out


@jax.jit
def update(state: LWPRState, x: jax.Array, y: jax.Array) -> tuple[LWPRState, jax.Array]:
    """One LWPR update with the sample (x, y) (``lwpr_update``, spec §3).

    Each output's RF set is updated independently (vmapped over outputs). A sample with a
    non-finite entry in x or y is skipped and counted in ``n_skipped``; the state is otherwise
    unchanged.

    Args:
      state: the model.
      x: (n_in,) raw input.
      y: (n_out,) raw target (a scalar is accepted for n_out = 1).

    Returns:
      (state', yp): the new model and the a-posteriori prediction (n_out,) made during the
      update (spec §3.4: only updated, trustworthy RFs; 0 if there are none).
    """
    return update_impl(state, x, y)


@jax.jit
def fit(state: LWPRState, X: jax.Array, Y: jax.Array) -> tuple[LWPRState, jax.Array]:
    """Feed a stream of samples in order, as one ``lax.scan`` of :func:`update`.

    Args:
      state: the model.
      X: (T, n_in) inputs; Y: (T, n_out) targets ((T,) accepted for n_out = 1).

    Returns:
      (state', Yp): the final model and the (T, n_out) a-posteriori predictions.
    """
    dt = state.params.w_gen.dtype
    X = jnp.asarray(X, dt)
    Y = jnp.asarray(Y, dt)
    if Y.ndim == 1:
        Y = Y[:, None]
    return jax.lax.scan(lambda s, xy: update_impl(s, xy[0], xy[1]), state, (X, Y))


@functools.partial(jax.jit, static_argnames=("output",))
def add_rf(
    state: LWPRState,
    x: jax.Array,
    value: jax.Array,
    slope: jax.Array | None = None,
    *,
    output: int = 0,
    kappa: jax.Array | float = 1.0,
) -> LWPRState:
    """Create one RF at x for ``output`` holding a given local model (spec §3.3, §9).

    In raw units the model is y(x') = value + slopeᵀ(x' − x). It is converted to normalised
    units (b = value/norm_out, g_j = slope_j · norm_in_j / norm_out) and written into the first
    free slot with the init metric (init_D, init_alpha). With ``slope``, the RF is seeded as if κ
    samples had produced the model, predicts exactly that model from birth and counts as
    trustworthy; without, it is the reference's fresh RF (beta0 = value/norm_out, R = 2).
    If the capacity is full, the RF is refused and counted in ``n_refused``.

    Args:
      state: the model.
      x: (n_in,) raw centre.
      value: raw intercept at x (scalar).
      slope: optional (n_in,) raw gradient.
      output: output index (static).
      kappa: pseudo-count of the given model (> 0).

    Returns:
      The new state.
    """
    cfg, p = state.config, state.params
    dt = p.w_gen.dtype
    if not 0 <= output < cfg.n_out:
        raise ValueError(f"output must be in [0, {cfg.n_out}), got {output}")
    x = jnp.asarray(x, dt)
    if x.shape != (cfg.n_in,):
        raise ValueError(f"x must have shape ({cfg.n_in},), got {x.shape}")
    xn = x / p.norm_in
    b = jnp.asarray(value, dt) / p.norm_out[output]
    g = None
    if slope is not None:
        slope = jnp.asarray(slope, dt)
        if slope.shape != (cfg.n_in,):
            raise ValueError(f"slope must have shape ({cfg.n_in},), got {slope.shape}")
        g = slope * p.norm_in / p.norm_out[output]
    rf = add_prune.make_rf(
        cfg, p, xn, p.init_M, p.init_D, p.init_alpha, b, min(2, cfg.n_in), slope=g, kappa=kappa
    )
    rfs_d = jax.tree_util.tree_map(lambda a: a[output], state.rfs)
    rfs_d, _, refused = add_prune.write_rf(rfs_d, rf, jnp.asarray(True))
    rfs = jax.tree_util.tree_map(lambda a, b_: a.at[output].set(b_), state.rfs, rfs_d)
    return state._replace(
        rfs=rfs, n_refused=state.n_refused.at[output].add(refused.astype(jnp.int32))
    )
