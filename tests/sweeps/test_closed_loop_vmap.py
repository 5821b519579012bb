"""The closed loop is a pure function of (model, gains, hyperparameters): it vmaps."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dynamics
from sweeps import control
from sweeps import trajectory as tr
from sweeps.closed_loop import LoopConfig, LoopParams, Reference, make_closed_loop
from sweeps.settings import Settings, init_lwpr, normalisation


@pytest.mark.slow
def test_vmap_over_gains_and_lwpr_hyperparameters():
    robot = dynamics.puma560()
    model = dynamics.perturb(robot, scale=1.1)
    traj, _ = tr.joint_trajectory(robot, tr.SPEEDS["slow"], 1.0 / 400.0)
    n = 80
    ref = Reference(traj.q[:n], traj.qd[:n], traj.qdd[:n])
    norm_in, norm_out = normalisation(traj, np.full(6, 10.0))
    lw = init_lwpr(Settings(capacity=32), norm_in, norm_out)
    loop = make_closed_loop(robot, LoopConfig(controller="lwpr", prior="full", plant="native"))
    g = control.default_gains(model, traj.q[0])
    s0 = loop.init(traj.q[0], jnp.zeros(6), lw)
    w_gen = jnp.array([0.1, 0.3])
    omega = jnp.array([4.0, 6.0])

    def one(wg, om):
        p = LoopParams(control.Gains(g.kp * (om / 5.0) ** 2, g.kd * om / 5.0))
        s = s0._replace(lwpr=s0.lwpr._replace(params=s0.lwpr.params._replace(w_gen=wg)))
        _, log = loop.run(model, p, s, ref)
        return log.q[-1], log.n_rfs[-1]

    qb, rb = jax.vmap(one)(w_gen, omega)
    for i in range(2):
        qi, ri = one(w_gen[i], omega[i])
        np.testing.assert_allclose(np.asarray(qb[i]), np.asarray(qi), atol=1e-9)
        np.testing.assert_array_equal(np.asarray(rb[i]), np.asarray(ri))
