"""The full joint-space model: inverse and forward dynamics, gravity and mass matrix."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dynamics.aba import aba
from dynamics.friction import friction
from dynamics.rnea import rnea, rnea_rigid
from dynamics.robot import Robot, armature, check_joint_vector


def inverse_dynamics(robot: Robot, q, qd, qdd) -> jax.Array:
    """tau = M(q) qdd + C(q, qd) qd + G(q) + tau_f(qd): RNEA + armature + friction, (n,).

    Equals RTB's ``Puma560().rne(q, qd, qdd)`` (docs/robot.md §1).
    """
    return rnea(robot, q, qd, qdd) + friction(robot, qd)


def gravity(robot: Robot, q) -> jax.Array:
    """Gravity torque G(q) = RNEA(q, 0, 0), (n,). Equals RTB's ``gravload(q)``."""
    q = check_joint_vector(robot, "q", q)
    zero = jnp.zeros_like(q)
    return rnea_rigid(robot, q, zero, zero)


def mass_matrix(robot: Robot, q) -> jax.Array:
    """Joint-space inertia M(q) including armature G^2 Jm on the diagonal, (n, n).

    Column j is the RNEA at qd = 0, qdd = e_j without gravity. Equals RTB's ``inertia(q)``.
    """
    q = check_joint_vector(robot, "q", q)
    n = robot.n
    zero = jnp.zeros_like(q)
    no_gravity = jnp.zeros(3, q.dtype)
    eye = jnp.eye(n, dtype=q.dtype)
    columns = jax.vmap(lambda e: rnea_rigid(robot, q, zero, e, gravity=no_gravity))(eye)
    return columns.T + jnp.diag(armature(robot))


def bias_forces(robot: Robot, q, qd) -> jax.Array:
    """h(q, qd) = C(q, qd) qd + G(q) + tau_f(qd), the torque at zero acceleration, (n,)."""
    return inverse_dynamics(robot, q, qd, jnp.zeros_like(jnp.asarray(q)))


def forward_dynamics(robot: Robot, q, qd, tau) -> jax.Array:
    """Joint accelerations qdd = M(q)^{-1} (tau - h(q, qd)), the inverse of `inverse_dynamics`, (n,).

    Computed in O(n) by the articulated-body algorithm (`dynamics.aba.aba`, Featherstone ch. 7),
    without forming M(q) or h(q, qd); it equals the Cholesky solve with `mass_matrix` and
    `bias_forces` to rounding (~1e-13 rad/s^2 on the Puma).
    """
    q = check_joint_vector(robot, "q", q)
    qd = check_joint_vector(robot, "qd", qd)
    tau = check_joint_vector(robot, "tau", tau)
    return aba(robot, q, qd, tau)
