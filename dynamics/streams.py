"""Time-ordered inverse-dynamics data streams for learning experiments and benchmarks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dynamics.model import inverse_dynamics
from dynamics.robot import Robot


def sum_of_sines_stream(
    robot: Robot,
    n: int,
    *,
    seed: int = 0,
    rate_hz: float = 100.0,
    n_sines: int = 4,
    amplitude: float = 0.6,
    rms_velocity: float = 1.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Smooth sum-of-sines joint trajectories and their torques, sampled in time order.

    Each joint follows q_j(t) = m_j + Σ_k A_jk sin(ω_jk t + φ_jk) around the middle m_j of its
    limits, with Σ_k A_jk = ``amplitude`` × half its range (so it stays inside the limits) and
    frequencies scaled so that the RMS joint velocity is ``rms_velocity``; qd and qdd are the
    analytic derivatives and y = τ = `inverse_dynamics`(robot, q, qd, qdd).

    Args:
      robot: the robot producing the torques (unbatched).
      n: number of samples; seed: random amplitudes, frequencies and phases;
      rate_hz: sampling rate; n_sines: sines per joint.

    Returns:
      (X, Y): (n, 3 n_joints) inputs x = (q, qd, qdd) and (n, n_joints) torques, float64 numpy.
    """
    rng = np.random.default_rng(seed)
    qlim = np.asarray(robot.qlim, dtype=np.float64)
    nj = qlim.shape[0]
    mid, half = qlim.mean(1), 0.5 * (qlim[:, 1] - qlim[:, 0])
    amp = rng.uniform(0.5, 1.0, (nj, n_sines))
    amp *= (amplitude * half / amp.sum(1))[:, None]
    omega = rng.uniform(0.2, 1.0, (nj, n_sines))
    omega *= (rms_velocity / np.sqrt(0.5 * np.sum((amp * omega) ** 2, 1)))[:, None]
    phase = rng.uniform(0, 2 * np.pi, (nj, n_sines))
    arg = omega * (np.arange(n)[:, None, None] / rate_hz) + phase
    q = mid + np.sum(amp * np.sin(arg), -1)
    qd = np.sum(amp * omega * np.cos(arg), -1)
    qdd = -np.sum(amp * omega**2 * np.sin(arg), -1)
    torque = jax.jit(jax.vmap(lambda a, b, c: inverse_dynamics(robot, a, b, c)))
    tau = np.asarray(torque(jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd)))
    return np.concatenate([q, qd, qdd], 1), tau
