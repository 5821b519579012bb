"""Recursive Newton-Euler inverse dynamics for a standard-DH revolute chain.

The Luh-Walker-Paul recursion as RTB codes it (``rne_dh``), with every quantity in the frame of its
link. Forward, with p*_i = (a_i, d_i sin alpha_i, d_i cos alpha_i) and z = (0, 0, 1):

    w_i   = R_i^T (w_{i-1} + z qd_i)
    dw_i  = R_i^T (dw_{i-1} + z qdd_i + w_{i-1} x z qd_i)
    dv_i  = dw_i x p*_i + w_i x (w_i x p*_i) + R_i^T dv_{i-1},      dv_0 = -g
    F_i   = m_i (dw_i x r_i + w_i x (w_i x r_i) + dv_i)
    N_i   = I_i dw_i + w_i x (I_i w_i)

and backward, from the tip (no external wrench):

    n_i   = R_{i+1} (n_{i+1} + (R_{i+1}^T p*_i) x f_{i+1}) + (p*_i + r_i) x F_i + N_i
    f_i   = R_{i+1} f_{i+1} + F_i
    tau_i = n_i . (R_i^T z) + G_i^2 Jm_i qdd_i

References:
  J. Y. S. Luh, M. W. Walker, R. P. C. Paul, "On-line computational scheme for mechanical
  manipulators", J. Dyn. Sys. Meas. Control 102 (1980); P. Corke, Robotics Toolbox.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dynamics import _vec as v
from dynamics.robot import Robot, armature, check_joint_vector


def rnea_rigid(robot: Robot, q, qd, qdd, gravity=None) -> jax.Array:
    """Rigid-body joint torques, no armature, no friction, (n,).

    Shapes are not checked here (see `rnea`). ``gravity`` overrides ``robot.gravity`` (3,).
    Parameters known at trace time are folded into the graph (see `dynamics._vec`).
    """
    n = robot.n
    g = v.constant(robot.gravity if gravity is None else gravity)
    a, d, offset = v.constant(robot.a), v.constant(robot.d), v.constant(robot.offset)
    m, r, inertia = v.constant(robot.m), v.constant(robot.r), v.constant(robot.I)
    cos_sin = jnp if isinstance(robot.alpha, jax.core.Tracer) else np  # see `_vec.constant`
    cos_a = v.constant(cos_sin.cos(robot.alpha), snap=True)
    sin_a = v.constant(cos_sin.sin(robot.alpha), snap=True)
    rots, pstar = [], []
    for i in range(n):
        theta = v.add(q[i], offset[i])
        rots.append((jnp.cos(theta), jnp.sin(theta), cos_a[i], sin_a[i]))
        pstar.append((a[i], v.mul(d[i], sin_a[i]), v.mul(d[i], cos_a[i])))

    w = dw = (0.0, 0.0, 0.0)
    dv = (v.mul(-1.0, g[0]), v.mul(-1.0, g[1]), v.mul(-1.0, g[2]))
    forces, moments = [], []
    for i in range(n):
        c = rots[i]
        w_prev = w
        w = v.rot_t(c, (w_prev[0], w_prev[1], v.add(w_prev[2], qd[i])))
        dw = v.rot_t(
            c,
            (
                v.add(dw[0], v.mul(w_prev[1], qd[i])),
                v.sub(dw[1], v.mul(w_prev[0], qd[i])),
                v.add(dw[2], qdd[i]),
            ),
        )
        dv = v.vadd(v.cross(dw, pstar[i]), v.cross(w, v.cross(w, pstar[i])), v.rot_t(c, dv))
        acc_com = v.vadd(v.cross(dw, r[i]), v.cross(w, v.cross(w, r[i])), dv)
        forces.append(v.scale(m[i], acc_com))
        moments.append(v.vadd(v.matvec(inertia[i], dw), v.cross(w, v.matvec(inertia[i], w))))

    f = nn = (0.0, 0.0, 0.0)
    tau = [None] * n
    for i in reversed(range(n)):
        if i < n - 1:
            c = rots[i + 1]
            nn = v.rot(c, v.vadd(nn, v.cross(v.rot_t(c, pstar[i]), f)))
            f = v.rot(c, f)
        nn = v.vadd(nn, v.cross(v.vadd(pstar[i], r[i]), forces[i]), moments[i])
        f = v.vadd(f, forces[i])
        tau[i] = v.add(v.mul(nn[1], rots[i][3]), v.mul(nn[2], rots[i][2]))
    return v.stack(tau, like=q[0])


def rnea(robot: Robot, q, qd, qdd) -> jax.Array:
    """Rigid-body plus armature torques, tau = RNEA(q, qd, qdd) + G^2 Jm qdd; no friction. (n,)

    Args:
      robot: a `Robot` (unbatched; use `jax.vmap` for batches of robots or states).
      q, qd, qdd: (n,) joint positions (rad), velocities (rad/s), accelerations (rad/s^2).
    """
    q = check_joint_vector(robot, "q", q)
    qd = check_joint_vector(robot, "qd", qd)
    qdd = check_joint_vector(robot, "qdd", qdd)
    return rnea_rigid(robot, q, qd, qdd) + armature(robot) * qdd
