"""The MJCF model and the two plants against `dynamics` (docs/robot.md §2 and §4).

Compiled objects are shared through module-scoped fixtures: one brax compile for the vmapped
one-step rollout, one for the closed-loop comparison (dt and sys are traced, so halving dt reuses
it).
"""

import os
import subprocess
import sys

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import dynamics  # noqa: E402
from dynamics import mjcf  # noqa: E402
from dynamics import plant as plants  # noqa: E402
from dynamics.aba import aba  # noqa: E402
from tests.subprocess_run import ROOT  # noqa: E402

DT = 5e-4


def _robots():
    nominal = dynamics.puma560()
    offsets = nominal._replace(offset=jnp.array([0.3, -0.2, 1.0, 0.5, -0.7, 2.0]))
    general_inertia = nominal._replace(
        I=nominal.I + 0.002 * jnp.array([[0, 1, 0.5], [1, 0, -0.3], [0.5, -0.3, 0]])[None]
    )
    return {
        "nominal": nominal,
        "perturbed": dynamics.perturb(nominal, scale=1.1),
        "random": dynamics.perturb(nominal, key=jax.random.PRNGKey(3), spread=0.1),
        "offsets": offsets,
        "nondiag_I": general_inertia,
    }


def _states(robot, num, seed=0, tau_max=100.0):
    rng = np.random.default_rng(seed)
    qlim = np.asarray(robot.qlim)
    n = robot.n
    q = rng.uniform(qlim[:, 0], qlim[:, 1], (num, n))
    qd = rng.uniform(-3.0, 3.0, (num, n))
    qdd = rng.uniform(-10.0, 10.0, (num, n))
    tau = rng.uniform(-tau_max, tau_max, (num, n))
    return q, qd, qdd, tau


# ---------------------------------------------------------------------------------------------
# (1) MuJoCo on the patched model equals dynamics.


@pytest.mark.parametrize("name", list(_robots()))
def test_mujoco_inverse_and_forward_match_dynamics(name):
    rob = _robots()[name]
    model = mjcf.mj_model(rob, DT)
    data = mujoco.MjData(model)
    viscous = np.asarray(dynamics.friction_coefficients(rob)[0])
    # eager vmap: compiling these per robot costs more than running them op by op
    inv = jax.vmap(lambda q, qd, qdd: dynamics.rnea(rob, q, qd, qdd))
    fwd = jax.vmap(lambda q, qd, tau: dynamics.forward_dynamics(rob, q, qd, tau))
    coul = jax.vmap(lambda qd: plants.coulomb(rob, qd))
    q, qd, qdd, tau = _states(rob, 200)
    tau_ref = np.asarray(inv(q, qd, qdd)) + viscous * qd
    qdd_ref = np.asarray(fwd(q, qd, tau))
    coulomb = np.asarray(coul(qd))
    err_inv = err_fwd = 0.0
    for k in range(len(q)):
        data.qpos[:], data.qvel[:], data.qacc[:] = q[k], qd[k], qdd[k]
        mujoco.mj_inverse(model, data)
        err_inv = max(err_inv, np.abs(data.qfrc_inverse - tau_ref[k]).max())
        data.ctrl[:], data.qfrc_applied[:] = tau[k], -coulomb[k]
        mujoco.mj_forward(model, data)
        err_fwd = max(err_fwd, np.abs(data.qacc - qdd_ref[k]).max())
    assert err_inv < 1e-10, err_inv  # measured ~5e-14 N m
    assert err_fwd < 1e-10, err_fwd  # measured ~4e-13 rad/s^2 (|qdd| up to ~600)


def test_native_aba_equals_forward_dynamics():
    robots = _robots()
    q, qd, _, tau = _states(robots["nominal"], 100, seed=2)
    ref = {
        k: jax.vmap(lambda q, qd, t, r=r: dynamics.forward_dynamics(r, q, qd, t))(q, qd, tau)
        for k, r in robots.items()
    }
    # robot traced (one compile for all robots), and robot closed over (zeros folded at trace time)
    traced = jax.jit(jax.vmap(aba, in_axes=(None, 0, 0, 0)))
    for k, r in robots.items():
        err = np.abs(np.asarray(traced(r, q, qd, tau)) - np.asarray(ref[k])).max()
        assert err < 1e-10, (k, err)  # measured ~3e-13 rad/s^2 (|qdd| up to ~600)
    nominal = robots["nominal"]
    closed = jax.jit(jax.vmap(lambda q, qd, t: aba(nominal, q, qd, t)))
    err = np.abs(np.asarray(closed(q, qd, tau)) - np.asarray(ref["nominal"])).max()
    assert err < 1e-10, err


def test_mjcf_placeholder_and_inertials(robot):
    xml = mjcf.mjcf_xml(robot, DT)
    assert 'integrator="Euler"' in xml and 'timestep="0.0005"' in xml
    model = mjcf.mj_model(robot, DT)
    assert (
        model.nu == model.nv == robot.n and model.opt.integrator == mujoco.mjtIntegrator.mjINT_EULER
    )
    np.testing.assert_allclose(
        model.dof_damping, dynamics.friction_coefficients(robot)[0], rtol=1e-15
    )
    np.testing.assert_allclose(model.dof_armature, dynamics.armature(robot), rtol=1e-15)
    np.testing.assert_allclose(model.opt.gravity, robot.gravity)
    # The principal decomposition reproduces Rx(alpha) I Rx(alpha)^T, link 3's inconsistent one too.
    _, _, iquat, moments = mjcf.link_inertials(robot)
    for i in range(robot.n):
        v = np.zeros(9)
        mujoco.mju_quat2Mat(v, iquat[i])
        v = v.reshape(3, 3)
        ca, sa = np.cos(robot.alpha[i]), np.sin(robot.alpha[i])
        rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
        np.testing.assert_allclose(
            v @ np.diag(moments[i]) @ v.T, rx @ np.asarray(robot.I[i]) @ rx.T, atol=1e-15
        )


def test_mjcf_rejects_bad_input(robot):
    batched = jax.tree.map(lambda x: jnp.stack([x, x]), robot)
    with pytest.raises(ValueError):
        mjcf.mjcf_xml(batched)
    with pytest.raises(ValueError):
        mjcf.mj_model(robot, dt=-1.0)
    with pytest.raises(ValueError):
        jax.jit(lambda r: mjcf.mjcf_xml(r))(robot)


# ---------------------------------------------------------------------------------------------
# (2) and (5): one step, vmapped, jitted and scanned, for both plants.

NUM_STATES = 16


@pytest.fixture(scope="module")
def plant_pair(robot):
    return plants.native_plant(robot, DT), plants.brax_plant(robot, DT)


@pytest.fixture(scope="module")
def one_step(robot, plant_pair):
    """Both plants, vmapped over NUM_STATES random states, one step via `rollout` (a scan)."""
    q, qd, _, tau = _states(robot, NUM_STATES, seed=1)
    out = {}
    for name, plant in zip(("native", "brax"), plant_pair, strict=True):
        fn = jax.jit(
            jax.vmap(lambda q, qd, tau, p=plant: plants.rollout(p, p.init(q, qd), tau[None]))
        )
        out[name] = fn(q, qd, tau)
    return (q, qd, tau), out


def test_brax_one_step_acceleration_is_forward_dynamics(robot, one_step):
    (q, qd, tau), out = one_step
    final, _ = out["brax"]
    qdd_ref = jax.vmap(lambda q, qd, tau: dynamics.forward_dynamics(robot, q, qd, tau))(q, qd, tau)
    err = np.abs(np.asarray(final.qdd) - np.asarray(qdd_ref)).max()
    assert err < 1e-9, err  # measured ~1e-13 rad/s^2
    # and the semi-implicit Euler update that follows it
    np.testing.assert_allclose(final.qd, qd + DT * np.asarray(qdd_ref), atol=1e-12)
    np.testing.assert_allclose(final.q, q + DT * np.asarray(final.qd), atol=1e-14)


def test_vmap_jit_scan_shapes(robot, one_step):
    (q, qd, tau), out = one_step
    n = robot.n
    for name in ("native", "brax"):
        final, (qs, qds) = out[name]
        assert final.q.shape == final.qd.shape == (NUM_STATES, n), name
        assert qs.shape == qds.shape == (NUM_STATES, 1, n), name
        np.testing.assert_array_equal(qs[:, 0], final.q)
    # The two plants take nearly the same step: semi-implicit Euler's q is off by dt^2/2 qdd
    # (<= 7.5e-5 rad at |qdd| <= 600 rad/s^2).
    dq = np.abs(np.asarray(out["native"][0].q) - np.asarray(out["brax"][0].q)).max()
    assert dq < 2e-4, dq


def test_native_step_unbatched_matches_vmapped(robot, plant_pair, one_step):
    native, _ = plant_pair
    (q, qd, tau), out = one_step
    s = native.step(native.init(q[0], qd[0]), tau[0])  # eager
    np.testing.assert_allclose(s.q, out["native"][0].q[0], atol=1e-15)
    np.testing.assert_allclose(s.qd, out["native"][0].qd[0], atol=1e-12)


def test_shape_errors(robot, plant_pair):
    native, brax = plant_pair
    n = robot.n
    for p in (native, brax):
        with pytest.raises(ValueError):
            p.init(jnp.zeros(n - 1), jnp.zeros(n))
        with pytest.raises(ValueError):
            p.init(jnp.zeros((2, n)), jnp.zeros((2, n)))
    s = native.init(jnp.zeros(n), jnp.zeros(n))
    with pytest.raises(ValueError):
        native.step(s, jnp.zeros((2, n)))
    with pytest.raises(ValueError):
        native.step(plants.NativeState(jnp.zeros(n + 1), jnp.zeros(n + 1)), jnp.zeros(n))
    with pytest.raises(ValueError):
        jax.jit(brax.step)(s, jnp.zeros(n + 1))
    batched = jax.tree.map(lambda x: jnp.stack([x, x]), robot)
    for make in (plants.native_plant, plants.brax_plant):
        with pytest.raises(ValueError):
            make(batched)
        with pytest.raises(ValueError):
            make(robot, dt=0.0)
    with pytest.raises(ValueError):
        plants.native_plant(robot, torque_limit=jnp.ones(n + 1))


def test_torque_limit_saturates(robot):
    n = robot.n
    limit = jnp.array([97.6, 186.4, 89.4, 24.2, 20.1, 21.3])
    sat = plants.native_plant(robot, DT, torque_limit=limit)
    raw = plants.native_plant(robot, DT)
    s0 = raw.init(jnp.zeros(n), jnp.zeros(n))
    big = 1e3 * jnp.ones(n)
    np.testing.assert_allclose(sat.step(s0, big).qd, raw.step(s0, limit).qd, atol=1e-15)


# ---------------------------------------------------------------------------------------------
# (3) Closed loop: brax (Euler, first order) against native (RK4) under the same PD law.

T_LOOP = 1.0


def _pd(robot, q0):
    m_diag = jnp.diag(dynamics.mass_matrix(robot, q0))
    kp, kd = 100.0 * m_diag, 20.0 * m_diag  # natural frequency 10 rad/s, damping ratio 1
    amp = jnp.array([0.4, 0.3, 0.3, 0.5, 0.4, 0.6])
    omega = 2.0 * jnp.pi * 0.5

    def control(t, q, qd):
        q_des = q0 + amp * jnp.sin(omega * t)
        qd_des = amp * omega * jnp.cos(omega * t)
        return dynamics.gravity(robot, q) + kp * (q_des - q) + kd * (qd_des - qd)

    return control


Q0 = np.deg2rad([0.0, 33.4, -192.0, 0.0, 68.6, 0.0])


@pytest.fixture(scope="module")
def closed_loop(robot, plant_pair):
    """A jitted loop running both plants side by side; dt, num_steps and brax's sys are traced."""
    sys = plants.brax_system(robot, DT)
    q0 = jnp.asarray(Q0)
    control = _pd(robot, q0)
    native, brax = plant_pair

    @jax.jit
    def run(sys, dt, num_steps):
        def body(k, carry):
            ns, bs, err = carry
            t = k * dt
            ns = plants._rk4_step(robot, dt, ns, control(t, ns.q, ns.qd))
            bs = plants._brax_step(robot, sys, bs, control(t, bs.q, bs.qd))
            return ns, bs, jnp.maximum(err, jnp.abs(ns.q - bs.q))

        init = (native.init(q0, jnp.zeros(6)), brax.init(q0, jnp.zeros(6)), jnp.zeros(6))
        return jax.lax.fori_loop(0, num_steps, body, init)

    def at(dt):
        s = sys.replace(opt=sys.opt.replace(timestep=jnp.asarray(dt)))
        ns, bs, err = run(s, jnp.asarray(dt), int(round(T_LOOP / dt)))
        return np.asarray(err), ns, bs

    return at


def test_brax_and_native_closed_loop_agree_first_order(closed_loop):
    err1, ns1, bs1 = closed_loop(DT)
    err2, _, _ = closed_loop(DT / 2)
    # Both loops stay bounded and track (sanity), and brax - native shrinks like dt (Euler).
    assert np.all(np.isfinite(np.asarray(ns1.q))) and np.all(np.isfinite(np.asarray(bs1.q)))
    assert err1.max() < 1e-3, err1  # measured 4.1e-4 rad (max over 1 s and joints); 8.3e-4 at 2 dt
    ratio = err1.max() / err2.max()
    assert 1.6 < ratio < 2.5, (err1, err2)


# ---------------------------------------------------------------------------------------------
# (4) RK4 is 4th order on a smooth case (no Coulomb friction, constant torque).


def test_native_rk4_fourth_order(robot):
    smooth = robot._replace(Tc=jnp.zeros_like(robot.Tc))
    q0 = jnp.asarray(Q0)
    tau = dynamics.gravity(smooth, q0) + jnp.array([20.0, -15.0, 5.0, 0.5, -0.5, 0.3])
    state0 = plants.NativeState(q0, jnp.array([0.5, -0.5, 0.8, 1.0, -1.0, 1.5]))
    horizon = 0.4

    @jax.jit
    def run(dt, num_steps):
        return jax.lax.fori_loop(
            0, num_steps, lambda _, s: plants._rk4_step(smooth, dt, s, tau), state0
        )

    def final(dt):
        s = run(jnp.asarray(dt), int(round(horizon / dt)))
        return np.concatenate([s.q, s.qd])

    ref = final(5e-4)
    errs = [np.abs(final(dt) - ref).max() for dt in (1.6e-2, 8e-3, 4e-3)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.6) & (orders < 4.4)), (errs, orders)


def test_native_step_equals_unrolled_rk4(robot):
    """The stage loop of `native_plant` is the textbook RK4 formula (to round-off)."""
    q, qd, _, tau = _states(robot, 32, seed=5)

    def unrolled(q, qd, tau):
        def f(q, qd):
            return qd, dynamics.forward_dynamics(robot, q, qd, tau)

        k1q, k1v = f(q, qd)
        k2q, k2v = f(q + 0.5 * DT * k1q, qd + 0.5 * DT * k1v)
        k3q, k3v = f(q + 0.5 * DT * k2q, qd + 0.5 * DT * k2v)
        k4q, k4v = f(q + DT * k3q, qd + DT * k3v)
        return (
            q + (DT / 6.0) * (k1q + 2.0 * k2q + 2.0 * k3q + k4q),
            qd + (DT / 6.0) * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
        )

    def looped(q, qd, tau):
        s = plants._rk4_step(robot, DT, plants.NativeState(q, qd), tau)
        return s.q, s.qd

    a, b = jax.jit(jax.vmap(unrolled))(q, qd, tau), jax.jit(jax.vmap(looped))(q, qd, tau)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_allclose(y, x, rtol=1e-12, atol=1e-12)


def test_mjx_import_from_threads_keeps_stdout():
    """Plants built in several threads at once (`sweeps.paper --jobs`) import mujoco.mjx with
    stdout redirected; overlapping redirects once left ``sys.stdout`` on a dead buffer, so the
    run printed nothing after it. A fresh process: four threads import at once, then print."""
    code = ("import sys, threading\n"
            "from dynamics import plant\n"
            "go = threading.Barrier(4)\n"
            "def one():\n"
            "    go.wait()\n"
            "    plant._import_mjx()\n"
            "ts = [threading.Thread(target=one) for _ in range(4)]\n"
            "[t.start() for t in ts]; [t.join() for t in ts]\n"
            "print('stdout still here', sys.stdout is sys.__stdout__)\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                       env=dict(os.environ, PYTHONPATH=ROOT), timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "stdout still here True" in p.stdout
    assert "Failed to import warp" not in p.stdout + p.stderr


# ---------------------------------------------------------------------------------------------
# (6) The MJX plant: MuJoCo's JAX port, the same Euler step as brax, against MuJoCo's C mj_step
# and the brax plant over a torque sequence, under jit and vmap.


def _has_mjx() -> bool:
    try:
        plants._import_mjx()
    except ImportError:
        return False
    return True


needs_mjx = pytest.mark.skipif(not _has_mjx(), reason="mujoco.mjx is not importable")

MJX_STEPS = 400  # 0.2 s at DT
#: Tolerances: brax's own one-step test grants its qdd 1e-9 rad/s^2 against the forward dynamics;
#: that bound integrated over the horizon gives qd and q.
MJX_TOL = {"qdd": 1e-9, "qd": 1e-9 * MJX_STEPS * DT, "q": 1e-9 * (MJX_STEPS * DT) ** 2}
#: brax's M^-1 is exact only at `init`: later steps refine the previous step's inverse by 10
#: Newton-Schulz iterations, and its qdd is off the forward dynamics by up to 7e-8 rad/s^2 here
#: (5e-9 relative, at |qd| up to 17 rad/s); the one-step test above does not see it. Against
#: brax the same rule from 1e-6 rad/s^2.
BRAX_TOL = {k: 1e3 * v for k, v in MJX_TOL.items()}


def _mjx_torques(robot, seed):
    """Gravity at Q0 plus a random walk of +-20 N m (smooth enough to keep the arm in range,
    rough enough that velocities reverse, i.e. the Coulomb term switches)."""
    rng = np.random.default_rng(seed)
    walk = np.cumsum(rng.uniform(-4.0, 4.0, (MJX_STEPS, robot.n)), axis=0)
    return np.asarray(dynamics.gravity(robot, jnp.asarray(Q0)))[None] + np.clip(walk, -20, 20)


MJX_QD0 = np.array([0.5, -0.4, 0.3, -1.0, 0.8, -1.2])


def _trace(plant, taus):
    """(q, qd, qdd) after each step of a scan from (Q0, MJX_QD0)."""

    def body(s, tau):
        s = plant.step(s, tau)
        return s, (s.q, s.qd, s.qdd)

    return jax.lax.scan(body, plant.init(jnp.asarray(Q0), jnp.asarray(MJX_QD0)), taus)[1]


@pytest.fixture(scope="module")
def mjx_runs(robot):
    """The MJX plant on two torque sequences: singly (jit) and as a batch of two (jit(vmap))."""
    plant = plants.mjx_plant(robot, DT)
    taus = np.stack([_mjx_torques(robot, 7), _mjx_torques(robot, 8)])
    single = jax.jit(lambda t: _trace(plant, t))
    singles = [jax.tree.map(np.asarray, single(t)) for t in taus]
    batch = jax.tree.map(np.asarray, jax.jit(jax.vmap(lambda t: _trace(plant, t)))(taus))
    return taus, singles, batch


def _mj_step_trace(robot, taus):
    """The same run in MuJoCo's C ``mj_step`` on the same model (Coulomb into ctrl, as the plant)."""
    model = mjcf.mj_model(robot, DT)
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = Q0, MJX_QD0
    out = []
    for tau in taus:
        data.ctrl[:] = tau - np.asarray(plants.coulomb(robot, jnp.asarray(data.qvel)))
        mujoco.mj_step(model, data)
        out.append((data.qpos.copy(), data.qvel.copy(), data.qacc.copy()))
    return tuple(np.stack(x) for x in zip(*out, strict=True))


def _assert_traces_close(a, b, what, tol=MJX_TOL):
    for name, x, y in zip(("q", "qd", "qdd"), a, b, strict=True):
        err = np.abs(x - y).max()
        assert err < tol[name], (what, name, err)


@needs_mjx
def test_mjx_plant_equals_mujoco_mj_step(robot, mjx_runs):
    taus, singles, _ = mjx_runs
    for tau, run in zip(taus, singles, strict=True):
        ref = _mj_step_trace(robot, tau)
        # measured 2e-17 rad, 3e-16 rad/s, 1e-13 rad/s^2: the same algorithm in float64
        _assert_traces_close(run, ref, "mj_step")
        assert np.any(np.diff(np.sign(run[1]), axis=0) != 0)  # some joint's velocity reversed
    # qdd is the forward dynamics (with Coulomb) at the state before the step, as brax's
    q = np.concatenate([Q0[None], singles[0][0][:-1]])
    qd = np.concatenate([MJX_QD0[None], singles[0][1][:-1]])
    fd = jax.vmap(lambda q, qd, t: dynamics.forward_dynamics(robot, q, qd, t))
    err = np.abs(singles[0][2] - np.asarray(fd(q, qd, taus[0]))).max()
    assert err < MJX_TOL["qdd"], err


@needs_mjx
def test_mjx_plant_equals_brax_plant(robot, mjx_runs):
    taus, singles, _ = mjx_runs
    brax = plants.brax_plant(robot, DT)
    ref = jax.tree.map(np.asarray, jax.jit(lambda t: _trace(brax, t))(taus[0]))
    # measured 3.3e-10 rad, 2.2e-9 rad/s, 7e-8 rad/s^2: brax's Newton-Schulz M^-1 (BRAX_TOL)
    _assert_traces_close(singles[0], ref, "brax", BRAX_TOL)


@needs_mjx
def test_mjx_plant_vmap_equals_single_runs(mjx_runs):
    _, singles, batch = mjx_runs
    for i, run in enumerate(singles):
        for x, y in zip(run, batch, strict=True):
            np.testing.assert_allclose(y[i], x, rtol=0, atol=1e-12)


@needs_mjx
def test_mjx_plant_checks_its_input(robot):
    n = robot.n
    plant = plants.mjx_plant(robot, DT)
    with pytest.raises(ValueError):
        plant.init(jnp.zeros(n - 1), jnp.zeros(n))
    with pytest.raises(ValueError):
        plant.step(plant.init(jnp.zeros(n), jnp.zeros(n)), jnp.zeros(n + 1))
    with pytest.raises(ValueError):
        plants.mjx_plant(jax.tree.map(lambda x: jnp.stack([x, x]), robot))
    with pytest.raises(ValueError):
        plants.mjx_plant(robot, dt=0.0)
    s = plant.init(jnp.zeros(n), jnp.zeros(n))
    assert isinstance(s, plants.MjxState) and s.q.dtype == jnp.float64
    np.testing.assert_array_equal(s.qdd, np.zeros(n))
