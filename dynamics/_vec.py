"""3-vectors and 3x3 matrices as tuples of scalars, with constant folding of exact zeros and ones.

The RNEA (`dynamics.rnea`) and the articulated-body algorithm (`dynamics.aba`) are written on
scalars rather than on small matrices: under `jax.vmap` every operation is
then an elementwise op on a batch, which XLA fuses well, whereas batched 3x3 products lower to slow
small-matrix kernels on CPU (docs/robot.md §3: 2.6 us against 8.5-21 us per Jacobian).

A scalar is either a JAX array (traced or not) or a Python float. Python floats come from robot
parameters known at trace time (`constant`); products with an exact 0 or +-1 and sums with an
exact 0 are folded before XLA sees them, which removes most of the work for a robot like the Puma
(zero link offsets, twists of 0 or +-90 degrees, diagonal inertias, COMs on axes).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

Vec = tuple  # (x, y, z) of scalars
Mat = tuple  # ((m00, m01, m02), (m10, m11, m12), (m20, m21, m22)), rows of scalars (or lists)


def constant(x, snap: bool = False):
    """``x`` as nested Python floats if it is concrete, else unchanged (a tracer).

    With ``snap``, values within 1e-15 of 0 or +-1 become exact (cos(pi/2) = 6e-17 becomes 0).
    Derive constants with numpy, not jnp: inside a trace (jit, make_jaxpr), jnp ops on concrete
    arrays are staged out and return tracers, which are then not folded.
    """
    if isinstance(x, jax.core.Tracer):
        return x
    a = np.asarray(x, dtype=np.float64)
    if snap:
        a = np.where(np.abs(a) < 1e-15, 0.0, a)
        a = np.where(np.abs(np.abs(a) - 1.0) < 1e-15, np.sign(a), a)
    return a.tolist()


def _is(x, value: float) -> bool:
    return isinstance(x, float) and x == value


def mul(a, b):
    if _is(a, 0.0) or _is(b, 0.0):
        return 0.0
    if _is(a, 1.0):
        return b
    if _is(b, 1.0):
        return a
    if _is(a, -1.0):
        return -b
    if _is(b, -1.0):
        return -a
    return a * b


def add(*xs):
    """Sum of scalars, skipping exact zeros."""
    terms = [x for x in xs if not _is(x, 0.0)]
    if not terms:
        return 0.0
    out = terms[0]
    for t in terms[1:]:
        out = out + t
    return out


def sub(a, b):
    if _is(b, 0.0):
        return a
    if _is(a, 0.0):
        return -b
    return a - b


def vadd(*vs: Vec) -> Vec:
    return tuple(add(*c) for c in zip(*vs, strict=True))


def scale(s, v: Vec) -> Vec:
    return (mul(s, v[0]), mul(s, v[1]), mul(s, v[2]))


def cross(a: Vec, b: Vec) -> Vec:
    return (
        sub(mul(a[1], b[2]), mul(a[2], b[1])),
        sub(mul(a[2], b[0]), mul(a[0], b[2])),
        sub(mul(a[0], b[1]), mul(a[1], b[0])),
    )


def matvec(m: Mat, v: Vec) -> Vec:
    """m v; m: 3x3 nested (lists of) scalars, v: Vec."""
    return tuple(add(mul(m[i][0], v[0]), mul(m[i][1], v[1]), mul(m[i][2], v[2])) for i in range(3))


def neg(a):
    return 0.0 if _is(a, 0.0) else -a


def dot(a: Vec, b: Vec):
    return add(*(mul(x, y) for x, y in zip(a, b, strict=True)))


def matmul(a: Mat, b: Mat) -> Mat:
    """a b for 3x3 matrices."""
    return tuple(
        tuple(add(*(mul(a[i][k], b[k][j]) for k in range(3))) for j in range(3)) for i in range(3)
    )


def transpose(a: Mat) -> Mat:
    return tuple(tuple(a[j][i] for j in range(3)) for i in range(3))


def madd(a: Mat, b: Mat) -> Mat:
    return tuple(tuple(add(a[i][j], b[i][j]) for j in range(3)) for i in range(3))


def msub(a: Mat, b: Mat) -> Mat:
    return tuple(tuple(sub(a[i][j], b[i][j]) for j in range(3)) for i in range(3))


def mscale(s, a: Mat) -> Mat:
    return tuple(tuple(mul(s, x) for x in row) for row in a)


def skew(p: Vec) -> Mat:
    """The cross-product matrix: skew(p) v = p x v."""
    return ((0.0, neg(p[2]), p[1]), (p[2], 0.0, neg(p[0])), (neg(p[1]), p[0], 0.0))


def outer(a: Vec, b: Vec, s=1.0) -> Mat:
    """s a b^T, each entry as (a_i b_j) s."""
    return tuple(tuple(mul(mul(a[i], b[j]), s) for j in range(3)) for i in range(3))


def rot(c, v: Vec) -> Vec:
    """R v with R = Rz(theta) Rx(alpha); c = (cos theta, sin theta, cos alpha, sin alpha)."""
    ct, st, ca, sa = c
    w1 = sub(mul(ca, v[1]), mul(sa, v[2]))
    w2 = add(mul(sa, v[1]), mul(ca, v[2]))
    return (sub(mul(ct, v[0]), mul(st, w1)), add(mul(st, v[0]), mul(ct, w1)), w2)


def rot_t(c, v: Vec) -> Vec:
    """R^T v with R = Rz(theta) Rx(alpha)."""
    ct, st, ca, sa = c
    u0 = add(mul(ct, v[0]), mul(st, v[1]))
    u1 = sub(mul(ct, v[1]), mul(st, v[0]))
    return (u0, add(mul(ca, u1), mul(sa, v[2])), sub(mul(ca, v[2]), mul(sa, u1)))


def materialize(*arrays) -> tuple:
    """The elements of (n,) arrays as scalars, each computed once: ``(x[0], ..., x[n-1])`` per array.

    XLA's CPU fusion copies cheap producers into every kernel that reads them, and it counts cos
    and sin as cheap: in the ABA each joint angle's cos and sin were evaluated five times, and in
    an RK4 step 254 times instead of 48. Here the arrays are written into one flat buffer by
    in-place updates (a dynamic-update-slice is not fused into its readers, so the buffer is
    computed once, one kernel per array) and the scalars are read from it.
    """
    n = jnp.shape(arrays[0])[0]
    buf = jnp.zeros((len(arrays) * n,), jnp.result_type(*arrays))
    for k, x in enumerate(arrays):
        buf = buf.at[k * n : (k + 1) * n].set(x)
    return tuple(tuple(buf[k * n + i] for i in range(n)) for k in range(len(arrays)))


def stack(scalars, like) -> jnp.ndarray:
    """Stack scalars along a new leading axis, with the shape and dtype of ``like``'s elements.

    Written as a chain of in-place updates rather than `jnp.stack`: XLA's CPU fusion emitter
    fuses a concatenate with the whole scalar DAG that feeds it and then recomputes that DAG for
    every operand, which made the RNEA about 100x slower (measured with jax 0.10.2).
    """
    out = jnp.zeros((len(scalars),) + jnp.shape(like), jnp.result_type(like))
    for i, s in enumerate(scalars):
        out = out.at[i].set(s)
    return out
