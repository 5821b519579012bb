"""Joint friction: viscous plus asymmetric Coulomb, joint side (docs/robot.md §1).

The constants are the robot's motor-side B and Tc seen through the gears (RTB's ``rne``); the
other readings of the paper's eq. 9 (RTB's B and Tc taken as joint-side constants, or no
friction) are robots of `dynamics.with_friction`, so this function, the plants and the priors
need no switch of their own.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from dynamics.robot import Robot, check_joint_vector, friction_coefficients


def coulomb(robot: Robot, qd: jax.Array) -> jax.Array:
    """Joint-side Coulomb torque |G| Tc(sign qd): |G|Tc+ (qd > 0), |G|Tc- < 0 (qd < 0), 0 at 0.

    The Coulomb part of `friction` (the torque needed to overcome it; eq. 9's C_f sign(qd)), (n,).
    """
    _, coulomb_pos, coulomb_neg = friction_coefficients(robot)
    return jnp.where(qd > 0, coulomb_pos, jnp.where(qd < 0, coulomb_neg, 0.0))


def friction(robot: Robot, qd) -> jax.Array:
    """Torque needed to overcome friction, tau_f = G^2 B qd + |G| Tc(sign qd), (n,).

    Tc(s) is Tc+ for qd > 0, Tc- (< 0) for qd < 0 and exactly 0 for qd = 0, as RTB's ``rne`` adds it.
    This is the negative of RTB's ``Puma560().friction(qd)``, which returns the torque friction
    exerts on the joint. Its derivative is the viscous term G^2 B (the Coulomb step has zero slope
    away from qd = 0).
    """
    qd = check_joint_vector(robot, "qd", qd)
    viscous, _, _ = friction_coefficients(robot)
    return viscous * qd + coulomb(robot, qd)
