"""The asterisk task (docs/experiment.md §4): task-space path and numerical IK in JAX.

The end effector draws 8 straight rays out of a centre point and back, at k * 45 deg in the base
y-z plane, orientation held fixed; every leg is a rest-to-rest minimum-jerk move
s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5, so the peak speed is v_max = 1.875 L / T.

Joint space by damped least squares on `dynamics.fkine` (6-D pose error, geometric Jacobian from
`jax.jacfwd`), warm-started along the path as one `lax.scan`; then qd = J^-1 v and
qdd = J^-1 (a - Jdot qd) with Jdot qd from `jax.jvp` (the angular velocity and acceleration are 0).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dynamics.kinematics import fkine
from dynamics.robot import Robot

CENTRE = (0.50, -0.15, 0.50)  #: m, base frame [ours].
ORIENTATION = ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0))  #: R of RTB's qn [ours].
Q0_DEG = (0.0, 33.4, -192.0, 0.0, 68.6, 0.0)  #: IK start near the centre [ours].
RAY_LENGTH = 0.18  #: m [ours].
N_RAYS = 8
SPEEDS = {"slow": 0.5, "fast": 2.5}  #: peak Cartesian speed (m/s) [paper].


class TaskPath(NamedTuple):
    """Sampled task-space reference: position, velocity, acceleration, (T, 3) each."""

    t: jax.Array  #: (T,) time (s).
    p: jax.Array  #: (T, 3) m.
    v: jax.Array  #: (T, 3) m/s.
    a: jax.Array  #: (T, 3) m/s^2.


class JointTrajectory(NamedTuple):
    """Desired joint trajectory, one row per control step."""

    t: jax.Array  #: (T,) s.
    q: jax.Array  #: (T, n) rad.
    qd: jax.Array  #: (T, n) rad/s.
    qdd: jax.Array  #: (T, n) rad/s^2.


def leg_time(v_max: float, length: float = RAY_LENGTH) -> float:
    """T = 1.875 L / v_max of one min-jerk leg (s)."""
    return 1.875 * length / v_max


def cycle_time(v_max: float, length: float = RAY_LENGTH) -> float:
    """One asterisk cycle: 2 N_RAYS legs (s)."""
    return 2 * N_RAYS * leg_time(v_max, length)


def min_jerk(tau):
    """s, s', s'' of the min-jerk profile at tau in [0, 1] (derivatives w.r.t. tau)."""
    s = tau**3 * (10 - 15 * tau + 6 * tau**2)
    ds = 30 * tau**2 * (1 - tau) ** 2
    dds = 60 * tau * (1 - tau) * (1 - 2 * tau)
    return s, ds, dds


def asterisk(
    v_max: float,
    dt: float,
    *,
    centre=CENTRE,
    length: float = RAY_LENGTH,
    n_cycles: int = 1,
) -> TaskPath:
    """The asterisk sampled every ``dt`` (s) over ``n_cycles`` cycles (numpy, then jnp).

    Ray k points along (0, cos(k 45 deg), sin(k 45 deg)); each ray is an out leg and a back leg.
    """
    T = leg_time(v_max, length)
    n = int(round(cycle_time(v_max, length) * n_cycles / dt))
    t = np.arange(n) * dt
    tc = np.mod(t, 2 * N_RAYS * T)
    leg = np.minimum((tc // T).astype(int), 2 * N_RAYS - 1)
    tau = np.clip((tc - leg * T) / T, 0.0, 1.0)
    ray = leg // 2
    out = (leg % 2) == 0
    ang = ray * 2 * np.pi / N_RAYS
    d = np.stack([np.zeros_like(ang), np.cos(ang), np.sin(ang)], -1)
    s, ds, dds = min_jerk(tau)
    sgn = np.where(out, 1.0, -1.0)
    pos = np.where(out, s, 1.0 - s)
    p = np.asarray(centre)[None] + length * pos[:, None] * d
    v = (length * sgn * ds / T)[:, None] * d
    a = (length * sgn * dds / T**2)[:, None] * d
    return TaskPath(*(jnp.asarray(z) for z in (t, p, v, a)))


def _vee(S):
    return jnp.stack([S[2, 1], S[0, 2], S[1, 0]])


def pose_error(robot: Robot, q, p_d, R_d) -> jax.Array:
    """6-D error (p_d - p, 0.5 sum_i R_i x R_d,i) of the pose at q."""
    T = fkine(robot, q)
    R = T[:3, :3]
    e_o = 0.5 * jnp.sum(jnp.cross(R.T, R_d.T), axis=0)
    return jnp.concatenate([p_d - T[:3, 3], e_o])


def geometric_jacobian(robot: Robot, q) -> jax.Array:
    """(6, n) base-frame Jacobian [v; omega] = J qd from jacfwd of fkine (omega from dR R^T)."""

    def frame(qq):
        return fkine(robot, qq)

    dT = jax.jacfwd(frame)(q)  # (4, 4, n)
    R = frame(q)[:3, :3]
    Jv = dT[:3, 3, :]
    Jw = jax.vmap(lambda dR: _vee(dR @ R.T), in_axes=2, out_axes=1)(dT[:3, :3, :])
    return jnp.concatenate([Jv, Jw], 0)


def _dls_solve(robot: Robot, q, p_d, R_d, iters: int, damping: float):
    def body(_, q):
        e = pose_error(robot, q, p_d, R_d)
        J = geometric_jacobian(robot, q)
        A = J @ J.T + damping**2 * jnp.eye(6, dtype=q.dtype)
        return q + J.T @ jnp.linalg.solve(A, e)

    return jax.lax.fori_loop(0, iters, body, q)


def ik_path(
    robot: Robot,
    p: jax.Array,
    *,
    R_d=ORIENTATION,
    q0=None,
    first_iters: int = 200,
    iters: int = 6,
    damping: float = 1e-6,
) -> tuple[jax.Array, jax.Array]:
    """Joint positions along a position path (T, 3) at fixed orientation, warm-started scan.

    Damped least squares, dq = J^T (J J^T + lambda^2 I)^-1 e, ``first_iters`` iterations from q0
    for the first point and ``iters`` (Newton-like, quadratic) for each next point from the
    previous solution. Returns (q (T, n), residual norm (T,)).
    """
    dtype = robot.a.dtype
    R_d = jnp.asarray(R_d, dtype)
    q0 = jnp.deg2rad(jnp.asarray(Q0_DEG if q0 is None else q0, dtype))
    q_first = _dls_solve(robot, q0, p[0], R_d, first_iters, 1e-2)
    q_first = _dls_solve(robot, q_first, p[0], R_d, iters, damping)

    def step(q, pd):
        q = _dls_solve(robot, q, pd, R_d, iters, damping)
        return q, (q, jnp.linalg.norm(pose_error(robot, q, pd, R_d)))

    _, (qs, res) = jax.lax.scan(step, q_first, p)
    return qs, res


def joint_rates(robot: Robot, q, v, a) -> tuple[jax.Array, jax.Array]:
    """qd = J^-1 [v; 0], qdd = J^-1 ([a; 0] - Jdot qd) at one sample (fixed orientation)."""
    J = geometric_jacobian(robot, q)
    z = jnp.zeros(3, q.dtype)
    qd = jnp.linalg.solve(J, jnp.concatenate([v, z]))
    _, Jdqd = jax.jvp(lambda qq: geometric_jacobian(robot, qq) @ qd, (q,), (qd,))
    qdd = jnp.linalg.solve(J, jnp.concatenate([a, z]) - Jdqd)
    return qd, qdd


@jax.jit
def _joint_trajectory(robot: Robot, path: TaskPath):
    q, res = ik_path(robot, path.p)
    qd, qdd = jax.vmap(lambda qq, vv, aa: joint_rates(robot, qq, vv, aa))(q, path.v, path.a)
    return JointTrajectory(path.t, q, qd, qdd), res


def joint_trajectory(robot: Robot, v_max: float, dt: float, *, n_cycles: int = 1, check=True):
    """The asterisk at peak speed ``v_max`` sampled every ``dt``, in joint space.

    Args:
      robot: kinematics used for IK (the DH parameters are exact in every model).
      v_max: peak Cartesian speed (m/s): `SPEEDS["slow"]` or `SPEEDS["fast"]`.
      dt: sample time (s), the control period.
      n_cycles: number of cycles (the trajectory is periodic).
      check: raise if the IK residual exceeds 1e-10.

    Returns:
      (`JointTrajectory`, `TaskPath`).
    """
    path = asterisk(v_max, dt, n_cycles=n_cycles)
    traj, res = _joint_trajectory(robot, path)
    if check and float(jnp.max(res)) > 1e-10:
        raise RuntimeError(f"IK residual {float(jnp.max(res)):.3g} > 1e-10")
    return traj, path


def tool_position(robot: Robot, q) -> jax.Array:
    """End-effector position(s), (..., 3), for a joint vector or a batch (..., n)."""
    q = jnp.asarray(q)
    f = lambda qq: fkine(robot, qq)[:3, 3]  # noqa: E731
    return jax.vmap(f)(q.reshape(-1, q.shape[-1])).reshape(q.shape[:-1] + (3,))
