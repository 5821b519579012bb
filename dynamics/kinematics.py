"""Forward kinematics in standard DH form (docs/robot.md §1)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dynamics.robot import Robot, check_joint_vector


def link_transform(a, d, alpha, theta) -> jax.Array:
    """``^{i-1}A_i = Rz(theta) Tz(d) Tx(a) Rx(alpha)`` as a (4, 4) homogeneous matrix."""
    ct, st = jnp.cos(theta), jnp.sin(theta)
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    zero, one = jnp.zeros_like(ct), jnp.ones_like(ct)
    return jnp.stack(
        [
            jnp.stack([ct, -st * ca, st * sa, a * ct]),
            jnp.stack([st, ct * ca, -ct * sa, a * st]),
            jnp.stack([zero, sa, ca, d * one]),
            jnp.stack([zero, zero, zero, one]),
        ]
    )


def link_frames(robot: Robot, q) -> jax.Array:
    """Poses of frames 1..n in the base frame, (n, 4, 4)."""
    q = check_joint_vector(robot, "q", q)
    theta = q + robot.offset
    frames = []
    t = jnp.eye(4, dtype=q.dtype)
    for i in range(robot.n):
        t = t @ link_transform(robot.a[i], robot.d[i], robot.alpha[i], theta[i])
        frames.append(t)
    return jnp.stack(frames)


def fkine(robot: Robot, q) -> jax.Array:
    """End-effector pose ``T = A_1 ... A_n`` (base and tool are identity), (4, 4).

    Equals RTB's ``Puma560().fkine(q).A``.
    """
    return link_frames(robot, q)[-1]
