"""3-vectors as tuples of scalars.

The RNEA is written on scalars rather than on small matrices: under `jax.vmap` every operation is
then an elementwise op on a batch, which XLA fuses well, whereas batched 3x3 products lower to slow
small-matrix kernels on CPU (spec `puma560.md` section 3: 2.6 us against 8.5-21 us per Jacobian).
"""

from __future__ import annotations

import jax.numpy as jnp

Vec = tuple  # (x, y, z) of scalar arrays


def add(*vs: Vec) -> Vec:
    return tuple(sum(c) for c in zip(*vs, strict=True))


def scale(s, v: Vec) -> Vec:
    return (s * v[0], s * v[1], s * v[2])


def cross(a: Vec, b: Vec) -> Vec:
    return (
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    )


def matvec(m, v: Vec) -> Vec:
    """m: (3, 3) array (traced), v: Vec."""
    return tuple(m[i, 0] * v[0] + m[i, 1] * v[1] + m[i, 2] * v[2] for i in range(3))


def rot(c, v: Vec) -> Vec:
    """R v with R = Rz(theta) Rx(alpha); c = (cos theta, sin theta, cos alpha, sin alpha)."""
    ct, st, ca, sa = c
    w1 = ca * v[1] - sa * v[2]
    w2 = sa * v[1] + ca * v[2]
    return (ct * v[0] - st * w1, st * v[0] + ct * w1, w2)


def rot_t(c, v: Vec) -> Vec:
    """R^T v with R = Rz(theta) Rx(alpha)."""
    ct, st, ca, sa = c
    u0 = ct * v[0] + st * v[1]
    u1 = -st * v[0] + ct * v[1]
    return (u0, ca * u1 + sa * v[2], -sa * u1 + ca * v[2])


def stack(scalars) -> jnp.ndarray:
    """Stack scalars (each of the same shape) along a new leading axis.

    Written as a chain of in-place updates rather than `jnp.stack`: XLA's CPU fusion emitter
    fuses a concatenate with the whole scalar DAG that feeds it and then recomputes that DAG for
    every operand, which made the RNEA about 100x slower (measured with jax 0.10.2).
    """
    out = jnp.zeros((len(scalars),) + jnp.shape(scalars[0]), jnp.result_type(*scalars))
    for i, s in enumerate(scalars):
        out = out.at[i].set(s)
    return out
