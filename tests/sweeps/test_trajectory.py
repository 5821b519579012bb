"""The asterisk task and its IK (docs/experiment.md §4)."""

import jax
import numpy as np
import pytest

import dynamics
from sweeps import trajectory as tr

DT = 1.0 / 400.0


@pytest.fixture(scope="module")
def slow(robot):
    return tr.joint_trajectory(robot, tr.SPEEDS["slow"], DT)


def test_timing():
    assert tr.leg_time(0.5) == pytest.approx(0.675)
    assert tr.cycle_time(0.5) == pytest.approx(10.8)
    assert tr.cycle_time(2.5) == pytest.approx(2.16)


def test_task_path_is_min_jerk_asterisk():
    path = tr.asterisk(0.5, DT)
    p, v = np.asarray(path.p), np.asarray(path.v)
    c = np.asarray(tr.CENTRE)
    assert np.allclose(p[0], c)
    dist = np.linalg.norm(p - c, axis=1)
    assert dist.max() == pytest.approx(tr.RAY_LENGTH, abs=1e-6)
    assert np.allclose(p[:, 0], c[0])  # the y-z plane
    assert np.linalg.norm(v, axis=1).max() == pytest.approx(0.5, rel=1e-4)
    # the path velocity and acceleration are the derivatives of the position
    assert np.allclose(np.gradient(p, DT, axis=0)[1:-1], v[1:-1], atol=2e-4)
    smooth = _away_from_leg_ends(len(p))
    fd_a = np.gradient(v, DT, axis=0)
    assert np.allclose(fd_a[smooth], np.asarray(path.a)[smooth], atol=2e-3)  # h^2 snap / 6


def _away_from_leg_ends(n):
    """Samples whose central difference does not straddle a leg end (the jerk jumps there)."""
    per_leg = int(round(tr.leg_time(0.5) / DT))
    k = np.arange(n)
    return (k % per_leg > 1) & (k % per_leg < per_leg - 1) & (k > 0) & (k < n - 1)


def test_ik_reproduces_the_path(robot, slow):
    traj, path = slow
    p = tr.tool_position(robot, traj.q)
    assert np.abs(np.asarray(p - path.p)).max() < 1e-8
    T = jax.vmap(lambda q: dynamics.fkine(robot, q))(traj.q)
    R = np.asarray(tr.ORIENTATION)
    assert np.abs(np.asarray(T[:, :3, :3]) - R).max() < 1e-8
    q = np.asarray(traj.q)
    lim = np.asarray(robot.qlim)
    assert np.all(q > lim[:, 0]) and np.all(q < lim[:, 1])
    assert np.rad2deg(np.abs(q[:, 4])).min() > 50.0  # clear of the wrist singularity
    np.testing.assert_allclose(np.rad2deg(q[0]), tr.Q0_DEG, atol=0.5)


def test_rates_agree_with_finite_differences(slow):
    traj, _ = slow
    q, qd, qdd = (np.asarray(a) for a in (traj.q, traj.qd, traj.qdd))
    fd_qd = np.gradient(q, DT, axis=0)
    fd_qdd = np.gradient(qd, DT, axis=0)
    m = _away_from_leg_ends(len(q))
    assert np.abs(fd_qd[m] - qd[m]).max() < 1e-4 * np.abs(qd).max()
    assert np.abs(fd_qdd[m] - qdd[m]).max() < 1e-3 * np.abs(qdd).max()
    # at the leg ends (acceleration continuous, jerk not) the difference is first order
    assert np.abs(fd_qdd[1:-1] - qdd[1:-1]).max() < 3e-2 * np.abs(qdd).max()


def test_spec_figures(robot, slow):
    traj, _ = slow
    assert np.abs(np.asarray(traj.qd)).max() == pytest.approx(1.1, abs=0.1)
    assert np.abs(np.asarray(traj.qdd)).max() == pytest.approx(5.0, abs=0.5)
    tau = jax.vmap(lambda a, b, c: dynamics.inverse_dynamics(robot, a, b, c))(
        traj.q, traj.qd, traj.qdd
    )
    np.testing.assert_allclose(
        np.abs(np.asarray(tau)).max(0), [47, 79, 14, 2.4, 1.8, 1.5], rtol=0.05
    )
    J = jax.vmap(lambda q: tr.geometric_jacobian(robot, q))(traj.q)
    assert np.linalg.svd(np.asarray(J), compute_uv=False).min() == pytest.approx(0.23, abs=0.01)
    fast, _ = tr.joint_trajectory(robot, tr.SPEEDS["fast"], DT)
    assert np.abs(np.asarray(fast.qdd)).max() == pytest.approx(130, rel=0.05)


def test_geometric_jacobian_matches_velocity(robot, slow):
    traj, path = slow
    k = 700
    J = tr.geometric_jacobian(robot, traj.q[k])
    tw = np.asarray(J @ traj.qd[k])
    assert np.allclose(tw[:3], np.asarray(path.v[k]), atol=1e-10)
    assert np.allclose(tw[3:], 0.0, atol=1e-10)
