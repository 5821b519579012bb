"""Activations of receptive fields: Gaussian and BiSquare kernels (docs/algorithm.md §3.1)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def distance(D: jax.Array, dx: jax.Array, diag_only: bool) -> jax.Array:
    """Squared Mahalanobis distance q = dxᵀ D dx of one RF.

    O(N) for a diagonal metric (the reference pays O(N²) even then, docs/algorithm.md §5.13).

    Args:
      D: (N,) diagonal or (N, N) metric.
      dx: (N,) offset x̂ − c.
      diag_only: whether D is stored as its diagonal.

    Returns:
      q, a scalar.
    """
    if diag_only:
        return jnp.sum(D * dx * dx)
    return dx @ (D @ dx)


def kernel(q: jax.Array, kind: str) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Activation w(q) and its derivatives w' = ∂w/∂q, w'' = ∂²w/∂q² (docs/algorithm.md §3.1).

    Gaussian: w = exp(−q/2), w' = −w/2, w'' = w/4.
    BiSquare: a = 1 − q/4; w = a², w' = −a/2, w'' = 1/8 if a ≥ 0, else all 0.

    Args:
      q: distances, any shape.
      kind: ``"gaussian"`` or ``"bisquare"``.

    Returns:
      (w, w', w''), each of q's shape.
    """
    if kind == "gaussian":
        w = jnp.exp(-0.5 * q)
        return w, -0.5 * w, 0.25 * w
    a = 1.0 - 0.25 * q
    inside = a >= 0
    zero = jnp.zeros_like(q)
    w = jnp.where(inside, a * a, zero)
    return w, jnp.where(inside, -0.5 * a, zero), jnp.where(inside, 0.125 + zero, zero)


def distances(
    c: jax.Array, D: jax.Array, active: jax.Array, x: jax.Array, diag_only: bool
) -> jax.Array:
    """q = (x̂ − c)ᵀ D (x̂ − c) of all K slots of one output; +inf for inactive slots.

    Args:
      c: (K, N) centres; D: (K, N) or (K, N, N) metrics; active: (K,) mask; x: (N,) input x̂.

    Returns:
      (K,) distances.
    """
    if diag_only:
        # an unrolled sum over the N columns, each read straight from c and D: one elementwise
        # loop fusion (a reduce here gets lowered to a slow library call on CPU, and a (K, N)
        # product D·dx·dx would be materialised for its N column readers)
        def term(n: int) -> jax.Array:
            dx = x[n] - c[:, n]
            return D[:, n] * dx * dx

        q = term(0)
        for n in range(1, c.shape[1]):
            q = q + term(n)
    else:
        q = jax.vmap(lambda d, v: distance(d, v, diag_only))(D, x[None, :] - c)
    return jnp.where(active, q, jnp.inf)


def q_threshold(thresh: jax.Array | float, kind: str) -> jax.Array:
    """The distance below which w(q) > thresh (w is decreasing in q): −2 log t or 4(1 − √t)."""
    t = jnp.asarray(thresh)
    if kind == "gaussian":
        return jnp.where(t > 0, -2.0 * jnp.log(jnp.where(t > 0, t, 1.0)), jnp.inf)
    return jnp.where(t > 0, 4.0 * (1.0 - jnp.sqrt(jnp.maximum(t, 0.0))), 4.0)
