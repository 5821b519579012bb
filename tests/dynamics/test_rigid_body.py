"""`dynamics` against the Robotics Toolbox and Pinocchio (docs/robot.md §1–§2)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pinocchio as pin
import pytest

import dynamics
from tests.dynamics.oracles import pinocchio_model, pinocchio_tool_placement, rtb_puma

N_STATES = 1000
TOL = 1e-10


@pytest.fixture(scope="module")
def states(robot):
    """1000 random states: q within the joint limits, |qd| <= 3 rad/s, |qdd| <= 10 rad/s^2."""
    rng = np.random.default_rng(0)
    qlim = np.asarray(robot.qlim)
    q = rng.uniform(qlim[:, 0], qlim[:, 1], (N_STATES, 6))
    qd = rng.uniform(-3, 3, (N_STATES, 6))
    qdd = rng.uniform(-10, 10, (N_STATES, 6))
    qd[:50, rng.integers(0, 6, 50)] = 0.0  # exact zeros, handled as RTB does
    qd[50] = 0.0
    return q, qd, qdd


def batched(fn, robot, *args):
    return np.asarray(jax.jit(jax.vmap(lambda *a: fn(robot, *a)))(*args))


def test_parameters_equal_rtb(robot):
    p = rtb_puma()
    for i, link in enumerate(p.links):
        np.testing.assert_array_equal(
            [robot.a[i], robot.d[i], robot.alpha[i], robot.m[i]],
            [link.a, link.d, link.alpha, link.m],
        )
        np.testing.assert_array_equal(robot.r[i], link.r)
        np.testing.assert_array_equal(robot.I[i], link.I)
        np.testing.assert_array_equal(
            [robot.Jm[i], robot.G[i], robot.B[i]], [link.Jm, link.G, link.B]
        )
        np.testing.assert_array_equal(robot.Tc[i], link.Tc)
        np.testing.assert_array_equal(robot.qlim[i], link.qlim)
    np.testing.assert_array_equal(robot.gravity, p.gravity)


def test_fkine_equals_rtb_and_pinocchio(robot, states):
    q = states[0]
    ours = batched(dynamics.fkine, robot, q)
    p = rtb_puma()
    rtb_poses = np.stack([p.fkine(qi).A for qi in q])
    np.testing.assert_allclose(ours, rtb_poses, rtol=0, atol=TOL)
    model = pinocchio_model(robot)
    data = model.createData()
    tool = pinocchio_tool_placement(robot)
    for qi, ti in zip(q[:200], ours[:200], strict=True):
        pin.forwardKinematics(model, data, qi)
        np.testing.assert_allclose((data.oMi[6] * tool).homogeneous, ti, atol=TOL)


@pytest.mark.parametrize(
    "terms",
    [
        dict(armature=False, viscous=False, coulomb=False),
        dict(armature=True, viscous=False, coulomb=False),
        dict(armature=False, viscous=True, coulomb=False),
        dict(armature=False, viscous=False, coulomb=True),
        dict(armature=True, viscous=True, coulomb=True),
    ],
    ids=["rigid", "armature", "viscous", "coulomb", "full"],
)
def test_inverse_dynamics_terms_equal_rtb(robot, states, terms):
    """Each term separately and in sum: rigid body, armature, viscous, Coulomb (zeros included)."""
    ours_robot = robot._replace(
        Jm=robot.Jm if terms["armature"] else jnp.zeros(6),
        B=robot.B if terms["viscous"] else jnp.zeros(6),
        Tc=robot.Tc if terms["coulomb"] else jnp.zeros((6, 2)),
    )
    q, qd, qdd = states
    ours = batched(dynamics.inverse_dynamics, ours_robot, q, qd, qdd)
    oracle = rtb_puma(**terms).rne(q, qd, qdd)
    np.testing.assert_allclose(ours, oracle, rtol=0, atol=TOL)


def test_rnea_and_friction_split(robot, states):
    q, qd, qdd = states
    np.testing.assert_allclose(
        batched(dynamics.rnea, robot, q, qd, qdd),
        rtb_puma(viscous=False, coulomb=False).rne(q, qd, qdd),
        rtol=0,
        atol=TOL,
    )
    p = rtb_puma()
    rtb_friction = np.stack([p.friction(v) for v in qd])
    np.testing.assert_allclose(batched(dynamics.friction, robot, qd), -rtb_friction, atol=1e-12)
    zero_rows = qd == 0
    assert zero_rows.any()
    viscous_only = batched(dynamics.friction, robot, qd)[zero_rows]
    np.testing.assert_array_equal(viscous_only, 0.0)


def test_rnea_equals_pinocchio(robot, states):
    """Pinocchio's rnea (with model.armature = G^2 Jm) equals our rigid body + armature."""
    q, qd, qdd = states
    model = pinocchio_model(robot)
    data = model.createData()
    ours = batched(dynamics.rnea, robot, q, qd, qdd)
    oracle = np.stack([pin.rnea(model, data, *s).copy() for s in zip(q, qd, qdd, strict=True)])
    np.testing.assert_allclose(ours, oracle, rtol=0, atol=TOL)


def test_gravity_equals_rtb(robot, states):
    q = states[0]
    np.testing.assert_allclose(
        batched(dynamics.gravity, robot, q), rtb_puma().gravload(q), rtol=0, atol=TOL
    )


def test_gravity_reference_values(robot):
    """docs/robot.md §1: gravity at qn and at qz."""
    qn = np.array([0, np.pi / 4, -np.pi, 0, np.pi / 4, 0])
    np.testing.assert_allclose(
        dynamics.gravity(robot, qn), [0, 31.64, 6.035, 0, 0.028, 0], atol=5e-3
    )
    np.testing.assert_allclose(
        dynamics.gravity(robot, np.zeros(6)), [0, 37.5, 0.25, 0, 0, 0], atol=0.05
    )


def test_mass_matrix_equals_rtb_and_pinocchio(robot, states):
    q = states[0]
    ours = batched(dynamics.mass_matrix, robot, q)
    np.testing.assert_allclose(ours, rtb_puma().inertia(q), rtol=0, atol=TOL)
    model = pinocchio_model(robot)
    data = model.createData()
    for qi, mi in zip(q[:300], ours[:300], strict=True):
        crba = pin.crba(model, data, qi)
        crba = np.triu(crba) + np.triu(crba, 1).T
        np.testing.assert_allclose(mi, crba, rtol=0, atol=TOL)


def test_mass_matrix_symmetric_positive_definite(robot, states):
    masses = batched(dynamics.mass_matrix, robot, states[0])
    np.testing.assert_allclose(masses, np.swapaxes(masses, 1, 2), rtol=0, atol=1e-14)
    assert np.linalg.eigvalsh(masses).min() > 0
    qn = np.array([0, np.pi / 4, -np.pi, 0, np.pi / 4, 0])
    np.testing.assert_allclose(
        np.diag(dynamics.mass_matrix(robot, qn)),
        [3.659, 4.414, 0.938, 0.193, 0.171, 0.194],
        atol=2e-3,
    )


def test_forward_dynamics_inverts_inverse_dynamics(robot, states):
    q, qd, qdd = states
    tau = batched(dynamics.inverse_dynamics, robot, q, qd, qdd)
    recovered = batched(dynamics.forward_dynamics, robot, q, qd, tau)
    np.testing.assert_allclose(recovered, qdd, rtol=0, atol=1e-9)


def test_forward_dynamics_equals_pinocchio_aba(robot, states):
    q, qd, qdd = states
    frictionless = robot._replace(B=jnp.zeros(6), Tc=jnp.zeros((6, 2)))
    tau = np.random.default_rng(1).uniform(-100, 100, q.shape)
    ours = batched(dynamics.forward_dynamics, frictionless, q, qd, tau)
    model = pinocchio_model(robot)
    data = model.createData()
    oracle = np.stack([pin.aba(model, data, *s).copy() for s in zip(q, qd, tau, strict=True)])
    np.testing.assert_allclose(ours, oracle, rtol=0, atol=1e-9)


def _x_function(robot):
    return lambda x: dynamics.inverse_dynamics(robot, x[:6], x[6:12], x[12:])


@pytest.mark.parametrize("jac", [jax.jacfwd, jax.jacrev], ids=["jacfwd", "jacrev"])
def test_jacobian_equals_pinocchio_derivatives(robot, states, jac):
    """d tau / d(q, qd, qdd) equals computeRNEADerivatives plus the viscous derivative G^2 B."""
    q, qd, qdd = (s[100:400] for s in states)
    x = np.concatenate([q, qd, qdd], axis=1)
    ours = np.asarray(jax.jit(jax.vmap(jac(_x_function(robot))))(x))
    assert ours.shape == (len(x), 6, 18)
    model = pinocchio_model(robot)
    data = model.createData()
    viscous = np.diag(np.asarray(dynamics.friction_coefficients(robot)[0]))
    for i in range(len(x)):
        pin.computeRNEADerivatives(model, data, q[i], qd[i], qdd[i])
        mass = np.triu(data.M) + np.triu(data.M, 1).T
        oracle = np.concatenate([data.dtau_dq, data.dtau_dv + viscous, mass], axis=1)
        np.testing.assert_allclose(ours[i], oracle, rtol=0, atol=1e-9)


def test_jacobian_equals_finite_differences(robot):
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.uniform(-1, 1, 6), rng.uniform(0.5, 2, 6), rng.uniform(-5, 5, 6)])
    fn = _x_function(robot)
    jac = np.asarray(jax.jacrev(fn)(x))
    h = 1e-6
    fd = np.stack([(fn(x + h * e) - fn(x - h * e)) / (2 * h) for e in np.eye(18)], axis=1)
    np.testing.assert_allclose(jac, fd, rtol=0, atol=1e-6)


def test_vmap_over_robots(robot, states):
    keys = jax.random.split(jax.random.key(0), 4)
    robots = jax.vmap(lambda k: dynamics.perturb(robot, key=k, spread=0.1))(keys)
    q, qd, qdd = (s[0] for s in states)
    batched_tau = jax.jit(jax.vmap(dynamics.inverse_dynamics, in_axes=(0, None, None, None)))(
        robots, q, qd, qdd
    )
    for i in range(4):
        single = jax.tree.map(lambda leaf, i=i: leaf[i], robots)
        np.testing.assert_allclose(
            batched_tau[i], dynamics.inverse_dynamics(single, q, qd, qdd), rtol=0, atol=1e-12
        )


def test_perturb_scale_changes_only_dynamic_parameters(robot):
    p = dynamics.perturb(robot, scale=1.1)
    for field in ("m", "I", "Jm", "B", "Tc"):
        np.testing.assert_allclose(
            getattr(p, field), 1.1 * np.asarray(getattr(robot, field)), rtol=1e-15
        )
    for field in ("a", "d", "alpha", "offset", "r", "G", "qlim", "gravity"):
        np.testing.assert_array_equal(getattr(p, field), getattr(robot, field))
    q = np.array([0.3, 0.5, -2.0, 0.1, 0.7, 0.2])
    np.testing.assert_array_equal(dynamics.fkine(p, q), dynamics.fkine(robot, q))
    # Every term of the model is linear in the scaled parameters, so the torque scales exactly.
    qd, qdd = np.full(6, 0.4), np.linspace(-2, 2, 6)
    np.testing.assert_allclose(
        dynamics.inverse_dynamics(p, q, qd, qdd),
        1.1 * dynamics.inverse_dynamics(robot, q, qd, qdd),
        rtol=1e-12,
        atol=1e-12,
    )


def test_perturb_random_is_seeded_and_bounded(robot):
    key = jax.random.key(7)
    p1 = dynamics.perturb(robot, key=key, spread=0.1)
    p2 = dynamics.perturb(robot, key=key, spread=0.1)
    for field in ("m", "I", "Jm", "B", "Tc"):
        a, b, nominal = (np.asarray(getattr(x, field)) for x in (p1, p2, robot))
        np.testing.assert_array_equal(a, b)
        nz = nominal != 0
        ratio = a[nz] / nominal[nz]
        assert np.all((ratio >= 0.9) & (ratio <= 1.1)) and np.ptp(ratio) > 0
    # One factor per inertia tensor: its shape (principal ratios) is preserved.
    ratio_i = (
        np.asarray(p1.I)[:, [0, 1, 2], [0, 1, 2]]
        / np.where(robot.I == 0, 1, robot.I)[:, [0, 1, 2], [0, 1, 2]]
    )
    for row, nominal in zip(ratio_i, np.asarray(robot.I)[:, [0, 1, 2], [0, 1, 2]], strict=True):
        vals = row[nominal != 0]
        np.testing.assert_allclose(vals, vals[0], rtol=1e-14)
    for field in ("a", "d", "alpha", "r", "G", "qlim", "gravity"):
        np.testing.assert_array_equal(getattr(p1, field), getattr(robot, field))
    p3 = dynamics.perturb(robot, key=jax.random.key(8), spread=0.1)
    assert not np.allclose(p3.m[1:], p1.m[1:])


def test_perturb_with_a_traced_scale():
    robot = dynamics.puma560()
    scales = jnp.array([0.9, 1.1, 1.3])
    batch = jax.vmap(lambda s: dynamics.perturb(robot, scale=s))(scales)
    for i, sc in enumerate([0.9, 1.1, 1.3]):
        one = dynamics.perturb(robot, scale=sc)
        for f in ("m", "I", "Jm", "B", "Tc"):
            np.testing.assert_allclose(getattr(batch, f)[i], getattr(one, f), rtol=1e-15)


def test_perturb_rejects_bad_arguments(robot):
    with pytest.raises(ValueError):
        dynamics.perturb(robot)
    with pytest.raises(ValueError):
        dynamics.perturb(robot, scale=-1.0)
    with pytest.raises(ValueError):
        dynamics.perturb(robot, key=jax.random.key(0))
    with pytest.raises(ValueError):
        dynamics.perturb(robot, key=jax.random.key(0), spread=1.5)


@pytest.mark.parametrize(
    "call",
    [
        lambda r: dynamics.inverse_dynamics(r, np.zeros(5), np.zeros(6), np.zeros(6)),
        lambda r: dynamics.rnea(r, np.zeros(6), np.zeros((2, 6)), np.zeros(6)),
        lambda r: dynamics.gravity(r, np.zeros((6, 1))),
        lambda r: dynamics.mass_matrix(r, 0.0),
        lambda r: dynamics.fkine(r, np.zeros(7)),
        lambda r: dynamics.forward_dynamics(r, np.zeros(6), np.zeros(6), np.zeros(3)),
        lambda r: dynamics.friction(r, np.zeros(6, dtype=complex)),
    ],
)
def test_shape_errors(robot, call):
    with pytest.raises(ValueError):
        call(robot)


def test_functions_jit_and_differentiate(robot):
    q = jnp.array([0.1, 0.2, -1.0, 0.3, 0.5, 0.1])
    tau_fn = jax.jit(dynamics.inverse_dynamics)
    np.testing.assert_allclose(tau_fn(robot, q, q, q), dynamics.inverse_dynamics(robot, q, q, q))
    grad_gravity = jax.grad(lambda m: dynamics.gravity(robot._replace(m=m), q).sum())(robot.m)
    assert np.all(np.isfinite(grad_gravity))
    # Gravity is linear in the masses: the gradient times the masses gives back the torque sum.
    np.testing.assert_allclose(grad_gravity @ robot.m, dynamics.gravity(robot, q).sum(), rtol=1e-12)
