"""Distance-metric learning: derivatives of the LWPR cost and the optax update rule (docs/algorithm.md §3.2c).

The metric step is a gradient step on the Cholesky factor M with per-element learning rates. It is
expressed as an optax chain (``metric_optimizer="reference"``)::

    reference_metric_optimizer = chain(scale_by_transient(), scale_by_lwpr_rate(...))

``scale_by_transient`` multiplies the gradient by the transient multiplier T, and
``scale_by_lwpr_rate`` applies the per-element rates α (fixed, or adapted by IDBD, Sutton 1992)
and the reference's one-sided ΔM safety rule. Both read the extra arguments ``transient=T`` and
``curvature=∂²J/∂M²``. A named optax optimizer (``metric_optimizer="adam"``, ...) can replace the
chain; it runs after ``scale_by_transient`` at the traced rate ``metric_rate``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax


class LWPRRateState(NamedTuple):
    """Per-element learning-rate state of one RF's metric (metric-shaped leaves)."""

    alpha: jax.Array  #: learning rates α (= exp(b) under IDBD, halved by the safety rule).
    b: jax.Array  #: IDBD log-rates.
    h: jax.Array  #: IDBD memory terms h_M.


def scale_by_transient() -> optax.GradientTransformationExtraArgs:
    """Multiply the gradient by the transient multiplier T = min(1, (sum_e2/E)⁴) (docs/algorithm.md §3.2c).

    Reads the extra argument ``transient`` (a scalar).

    Returns:
      A stateless optax transformation.
    """

    def init_fn(params: jax.Array) -> optax.EmptyState:
        del params
        return optax.EmptyState()

    def update_fn(updates, state, params=None, *, transient=1.0, **extra):
        del params, extra
        return jax.tree_util.tree_map(lambda g: transient * g, updates), state

    return optax.GradientTransformationExtraArgs(init_fn, update_fn)


def h_bound(dtype: Any) -> float:
    """The bound h_max = √(finfo(dtype).max) on the IDBD memory terms (see `scale_by_lwpr_rate`)."""
    return math.sqrt(float(jnp.finfo(dtype).max))


def _nan_to_zero(a: jax.Array) -> jax.Array:
    return jnp.where(jnp.isnan(a), jnp.zeros_like(a), a)


def scale_by_lwpr_rate(
    init_alpha: jax.Array, *, meta: bool = False, meta_rate: jax.Array | float = 250.0
) -> optax.GradientTransformationExtraArgs:
    """Per-element rates, optional IDBD, and the ΔM safety rule of the reference (docs/algorithm.md §3.2c).

    With g the (already T-scaled) gradient, T the transient multiplier and C = ∂²J/∂M²:

    IDBD (only if ``meta``)::

        b := clip(b − clip(meta_rate · g · h, −0.1, 0.1), −10, 10);  α := exp(b)
        h := clip(h · max(0, 1 − α T C) − α g, −h_max, h_max),  h_max = √(largest finite float)

    Step::

        ΔM = α g;  if ΔM > 0.1 · max|M| (signed test): α := α/2 and the element is not updated,
        else the update is −ΔM.

    Bounds (not in the reference, which overflows): where the curvature C is negative the factor
    max(0, 1 − α T C) exceeds 1 and h grows geometrically; over a long time-ordered stream it
    reaches ~1e18 in float64 and overflows to inf in float32 (~3e38), after which
    meta_rate · g · h = 0 · inf = NaN poisons b, α and M, and the RF never activates again. h is
    therefore clipped to ±h_max with h_max = √(finfo(dtype).max) (≈1.8e19 in float32, ≈1.3e154 in
    float64), so that the products g · h, α T C · h stay finite or at worst ±inf, never 0 · inf.
    The clip changes nothing that matters: b moves by clip(meta_rate · g · h, ±0.1), and for
    |h| ≥ h_max that step is already ±0.1 for every |g| ≥ 0.1 / (meta_rate · h_max) (≈2e-23 in
    float32); float64 runs never reach the bound. As a last guard a NaN step (a non-finite
    gradient) is taken as 0 for b and h, and a non-finite ΔM leaves that element of M (and its
    rate) unchanged: a finite metric stays finite.

    Args:
      init_alpha: initial rates, broadcastable to M.
      meta: enable IDBD.
      meta_rate: IDBD rate (may be a traced array).

    Returns:
      An optax transformation whose state is :class:`LWPRRateState` and whose updates are −ΔM.

    References:
      Sutton, "Adapting bias by gradient descent: an incremental version of delta-bar-delta",
      AAAI 1992. Vijayakumar, D'Souza, Schaal, Neural Computation 17 (2005).
    """

    def init_fn(params: jax.Array) -> LWPRRateState:
        alpha = jnp.broadcast_to(jnp.asarray(init_alpha, params.dtype), params.shape)
        return LWPRRateState(alpha=alpha, b=jnp.log(alpha + 1e-10), h=jnp.zeros_like(params))

    def update_fn(updates, state, params=None, *, transient=1.0, curvature=None, **extra):
        del extra
        g = updates
        alpha, b, h = state
        if meta:
            h_max = h_bound(h.dtype)
            aux = jnp.clip(_nan_to_zero(meta_rate * g * h), -0.1, 0.1)
            b = jnp.clip(b - aux, -10.0, 10.0)
            alpha = jnp.exp(b)
            curv = jnp.zeros_like(g) if curvature is None else curvature
            h = h * jnp.maximum(0.0, 1.0 - alpha * transient * curv) - alpha * g
            h = jnp.clip(_nan_to_zero(h), -h_max, h_max)
        delta = alpha * g
        max_m = jnp.max(jnp.abs(params))
        reject = delta > 0.1 * max_m
        bad = ~jnp.isfinite(delta)
        alpha = jnp.where(reject & ~bad, 0.5 * alpha, alpha)
        out = jnp.where(reject | bad, jnp.zeros_like(delta), -delta)
        return out, LWPRRateState(alpha=alpha, b=b, h=h)

    return optax.GradientTransformationExtraArgs(init_fn, update_fn)


def reference_metric_optimizer(
    init_alpha: jax.Array, *, meta: bool = False, meta_rate: jax.Array | float = 250.0
) -> optax.GradientTransformationExtraArgs:
    """The reference's metric rule as an optax chain: transient scaling, then rates + safety.

    Args:
      init_alpha: initial per-element rates (``init_alpha`` of docs/algorithm.md §2).
      meta: IDBD meta-learning of the rates.
      meta_rate: IDBD rate.

    Returns:
      ``optax.chain(scale_by_transient(), scale_by_lwpr_rate(init_alpha, meta, meta_rate))``.
    """
    return optax.chain(
        scale_by_transient(), scale_by_lwpr_rate(init_alpha, meta=meta, meta_rate=meta_rate)
    )


def metric_optimizer_for(cfg: Any, params: Any) -> optax.GradientTransformationExtraArgs:
    """The metric optimizer of a model, from its name (``cfg.metric_optimizer``).

    ``"reference"`` is `reference_metric_optimizer` (rates ``init_alpha``, IDBD if ``cfg.meta``);
    any other name is ``optax.<name>(metric_rate)`` after `scale_by_transient`, so the rate is a
    traced hyperparameter that ``vmap`` can sweep.
    """
    if cfg.metric_optimizer == "reference":
        return reference_metric_optimizer(
            params.init_alpha, meta=cfg.meta, meta_rate=params.meta_rate
        )
    step = getattr(optax, cfg.metric_optimizer)(params.metric_rate)
    return optax.with_extra_args_support(optax.chain(scale_by_transient(), step))


def is_reference_state(opt_state: Any) -> bool:
    """Whether a metric optimizer state is the reference chain's (EmptyState, LWPRRateState)."""
    return (
        isinstance(opt_state, tuple)
        and len(opt_state) == 2
        and isinstance(opt_state[1], LWPRRateState)
    )
