"""CT baseline in the closed loop (docs/experiment.md §5)."""

import jax.numpy as jnp
import numpy as np
import pytest

import dynamics
from sweeps import control
from sweeps import trajectory as tr
from sweeps.closed_loop import LoopConfig, LoopParams, Reference, make_closed_loop
from sweeps.protocol import rms_deg

#: CT with the default model (+10 %) on the brax plant, one slow cycle (deg), as in the README.
CT_SLOW_BRAX = [1.152, 1.823, 1.258, 0.828, 0.679, 0.552]


@pytest.fixture(scope="module")
def slow():
    robot = dynamics.puma560()
    traj, _ = tr.joint_trajectory(robot, tr.SPEEDS["slow"], 1.0 / 400.0)
    return robot, traj


def _ct(robot, model, traj, plant, n=None):
    n = traj.q.shape[0] if n is None else n
    ref = Reference(traj.q[:n], traj.qd[:n], traj.qdd[:n])
    loop = make_closed_loop(robot, LoopConfig(controller="ct", plant=plant))
    params = LoopParams(control.default_gains(model, traj.q[0]))
    _, log = loop.run(model, params, loop.init(traj.q[0], jnp.zeros(6)), ref)
    return rms_deg(log.q, ref.q), log


def test_gains_are_scaled_by_the_mass_matrix(slow):
    robot, traj = slow
    g = control.default_gains(robot, traj.q[0], omega=5.0, zeta=1.0)
    m = np.diag(np.asarray(dynamics.mass_matrix(robot, traj.q[0])))
    np.testing.assert_allclose(np.asarray(g.kp), 25.0 * m)
    np.testing.assert_allclose(np.asarray(g.kd), 10.0 * m)


def test_ct_exact_model_without_friction_tracks(slow):
    robot, traj = slow
    ideal = robot._replace(B=jnp.zeros_like(robot.B), Tc=jnp.zeros_like(robot.Tc))
    rms, _ = _ct(ideal, ideal, traj, "native", n=540)  # one ray, out and back
    # deg: only the zero-order hold of u over 2.5 ms remains (measured 0.001-0.022 deg), against
    # about 1 deg with the perturbed model
    assert rms.max() < 0.05
    assert rms.mean() < 0.015


def test_ct_perturbed_model_error_regression(slow):
    robot, traj = slow
    model = dynamics.perturb(robot, scale=1.1)
    rms, log = _ct(robot, model, traj, "brax")
    np.testing.assert_allclose(rms, CT_SLOW_BRAX, rtol=0.1, atol=0.05)
    assert rms.mean() == pytest.approx(np.mean(CT_SLOW_BRAX), rel=0.05)
    assert np.all(np.isfinite(np.asarray(log.u)))


def test_ct_on_the_mjx_plant_tracks_as_on_brax(slow):
    """One 864-step chunk of CT on the mjx plant and on the brax plant: the same Euler step, so
    the same loop, up to brax's Newton-Schulz M^-1 (about 5e-9 of qdd, tests/dynamics/test_plant.py).
    The PD loop is stable, so that difference stays small: measured 1.0e-9 deg of RMS, 1.6e-10 rad
    of q and 4.6e-8 rad/s² of the learning sample's q̈ (``state.qdd``, the same accelerometer on
    both plants); asserted 1e-6 deg (1e-6 of the ~1 deg RMS) and 1e-5 rad/s²."""
    robot, traj = slow
    pytest.importorskip("mujoco.mjx")
    model = dynamics.perturb(robot, scale=1.1)
    rms_mjx, log_mjx = _ct(robot, model, traj, "mjx", n=864)
    rms_brax, log_brax = _ct(robot, model, traj, "brax", n=864)
    np.testing.assert_allclose(rms_mjx, rms_brax, rtol=0, atol=1e-6)
    np.testing.assert_allclose(log_mjx.qdd, log_brax.qdd, rtol=0, atol=1e-5)
    assert 0.1 < rms_mjx.mean() < 5.0  # it tracks (about 1 deg, CT_SLOW_BRAX's order)
