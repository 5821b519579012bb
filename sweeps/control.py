"""Controllers of the experiment (docs/experiment.md §5): feed-forward model + PD.

    u = u_ff(q, qd, qdd_d) + K_p (q_d - q) + K_d (qd_d - qd)

- computed torque (CT): u_ff is the prior model (the perturbed full inverse dynamics);
- LWPR: u_ff is the LWPR prediction at x* = (q, qd, qdd_d), made with `jlwpr.with_prior` (an RF
  initialised from the prior's Taylor model is created where none is active, paper Fig. 1), or in
  the residual mode prior(x*) + LWPR(x*).

Gains [ours]: diagonal, the same for every controller, scaled by the diagonal of the model's mass
matrix at the start pose q0 so that every joint has the same natural frequency and damping ratio:
K_p = omega^2 diag M(q0), K_d = 2 zeta omega diag M(q0), omega = 5 rad/s, zeta = 1 (critically
damped). Gains are array leaves (`Gains`), so a sweep can vmap over them.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from dynamics.model import mass_matrix
from dynamics.robot import Robot

OMEGA = 5.0  #: rad/s, natural frequency of the PD loop [ours].
ZETA = 1.0  #: damping ratio [ours].


class Gains(NamedTuple):
    """Diagonal PD gains (array leaves)."""

    kp: jax.Array  #: (n,) N m / rad.
    kd: jax.Array  #: (n,) N m s / rad.


def default_gains(model: Robot, q0, *, omega: float = OMEGA, zeta: float = ZETA) -> Gains:
    """K_p = omega^2 m_jj, K_d = 2 zeta omega m_jj with m_jj = diag M(q0) of the model (n,)."""
    m = jnp.diag(mass_matrix(model, jnp.asarray(q0)))
    return Gains(kp=omega**2 * m, kd=2.0 * zeta * omega * m)


def pd(gains: Gains, q_d, qd_d, q, qd) -> jax.Array:
    """Feedback torque K_p (q_d - q) + K_d (qd_d - qd), (n,)."""
    return gains.kp * (q_d - q) + gains.kd * (qd_d - qd)


def learner_input(q, qd, qdd) -> jax.Array:
    """x = (q, qd, qdd), (3n,): the input of the inverse-dynamics model."""
    return jnp.concatenate([q, qd, qdd])
