"""Prior-knowledge RFs (paper eq. 8, Fig. 1; docs/algorithm.md §9) and the residual mode."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dynamics
import jlwpr


@pytest.fixture(scope="module")
def model(robot):
    """The controller's model: +10 % on masses, inertias, armature and friction."""
    return dynamics.perturb(robot, scale=1.1)


@pytest.fixture(scope="module")
def full_prior(model):
    """One prior object for the module, so that its compiled learner functions are shared."""
    return dynamics.make_prior(model, "full")


@pytest.fixture(scope="module")
def norm_in():
    return np.concatenate([np.full(6, 1.5), np.full(6, 1.0), np.full(6, 4.0)])


def random_x(rng):
    return np.concatenate(
        [rng.uniform(-1.5, 1.5, 6), rng.uniform(0.2, 1.0, 6), rng.uniform(-4, 4, 6)]
    )


SIZES = dict(capacity_limit=32, reg_limit=2, active_limit=8, init_D=0.5)


def empty(norm_in, **kw):
    return jlwpr.init(18, 6, norm_in=norm_in, **SIZES, **kw)


def with_prior(prior, norm_in, mode="taylor", jacobian="jacfwd", **kw):
    """The learner with ``prior`` over the test's small 18-D, 6-output model."""
    base = jlwpr.lwpr(18, 6, norm_in=norm_in, **SIZES, **kw)
    return jlwpr.with_prior(base, prior, mode=mode, jacobian=jacobian)


@pytest.mark.parametrize("diag_only", [True, False], ids=["diagonal", "full-metric"])
def test_cold_start_predicts_the_prior_and_its_taylor_model(full_prior, norm_in, diag_only):
    prior = full_prior
    learner = with_prior(prior, norm_in, kappa=5.0, diag_only=diag_only)
    rng = np.random.default_rng(0)
    for _ in range(3):
        x = random_x(rng)
        state, y = learner.predict(learner.init(), x)
        y = y.mean
        np.testing.assert_allclose(y, prior(x), rtol=0, atol=1e-9)
        np.testing.assert_array_equal(jlwpr.num_rfs(state), 1)
        # A point inside the new RF (w > w_gen, so nothing is created): the Taylor model.
        dx = rng.normal(0, 0.02, 18) * norm_in
        state2, y2 = learner.predict(state, x + dx)
        y2 = y2.mean
        np.testing.assert_array_equal(jlwpr.num_rfs(state2), 1)
        taylor = prior(x) + jax.jacfwd(prior)(x) @ dx
        np.testing.assert_allclose(y2, taylor, rtol=0, atol=1e-9)
        # The created RF's Jacobian is the prior's Jacobian at its centre.
        _, jac = jlwpr.predict_jacobian(state, x)
        np.testing.assert_allclose(jac, jax.jacfwd(prior)(x), rtol=0, atol=1e-9)


def test_exact_prior_predicts_the_true_torque(robot, norm_in):
    learner = with_prior(dynamics.make_prior(robot, "full"), norm_in, jacobian="jacrev")
    x = random_x(np.random.default_rng(1))
    _, y = learner.predict(learner.init(), x)
    np.testing.assert_allclose(
        y.mean, dynamics.inverse_dynamics(robot, x[:6], x[6:12], x[12:]), atol=1e-9
    )


def test_gravity_prior_rfs_predict_the_models_gravity(model, robot, norm_in):
    learner = with_prior(dynamics.make_prior(model, "gravity"), norm_in)
    q = np.array([0.3, 0.8, -2.5, 0.4, 0.9, -0.2])
    x = np.concatenate([q, np.zeros(12)])
    y = learner.predict(learner.init(), x)[1].mean
    np.testing.assert_allclose(y, dynamics.gravity(model, q), rtol=0, atol=1e-9)
    assert np.abs(y - dynamics.gravity(robot, q)).max() > 1.0  # the perturbed robot's, not the true


def test_training_sample_creates_the_rf_from_the_prior(full_prior, norm_in):
    prior = full_prior
    learner = with_prior(prior, norm_in, kappa=1e6)
    x = random_x(np.random.default_rng(2))
    y = np.asarray(prior(x)) + 3.0
    state, _ = learner.update(learner.init(), x, y)
    np.testing.assert_array_equal(jlwpr.num_rfs(state), 1)
    # With a huge pseudo-count, one contradicting sample barely moves the prior's model.
    np.testing.assert_allclose(jlwpr.predict(state, x).mean, prior(x), rtol=0, atol=1e-4)
    weak = with_prior(prior, norm_in, kappa=1.0)
    state_weak, _ = weak.update(weak.init(), x, y)
    shift = np.asarray(jlwpr.predict(state_weak, x).mean - prior(x))
    assert np.all(shift > 1.0)  # kappa = 1: the sample pulls the intercept about halfway


def test_residual_mode_cold_start_is_the_prior(model, norm_in):
    prior = dynamics.make_prior(model, "rbd")
    learner = with_prior(prior, norm_in, mode="residual")
    x = random_x(np.random.default_rng(3))
    state, y = learner.predict(learner.init(), x)
    np.testing.assert_allclose(y.mean, prior(x), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(jlwpr.num_rfs(state), 0)


def test_no_prior_is_plain_lwpr(norm_in):
    learner = with_prior(None, norm_in)
    rng = np.random.default_rng(4)
    X, Y = rng.normal(size=(50, 18)), rng.normal(size=(50, 6))
    s1, yp1 = learner.fit(empty(norm_in), X, Y)
    s2, yp2 = jlwpr.fit(empty(norm_in), X, Y)
    np.testing.assert_array_equal(yp1, yp2)
    for a, b in zip(jax.tree.leaves(s1.store), jax.tree.leaves(s2.store), strict=True):
        np.testing.assert_array_equal(a, b)


def test_non_finite_samples_create_nothing(full_prior, norm_in):
    learner = with_prior(full_prior, norm_in)
    x = random_x(np.random.default_rng(5))
    state, _ = learner.update(learner.init(), x, np.full(6, np.nan))
    np.testing.assert_array_equal(jlwpr.num_rfs(state), 0)
    assert int(state.n_skipped) == 1


def test_padded_chunk_rows_change_nothing(full_prior, norm_in):
    """As for plain LWPR (`update.scan_valid`): a padded last chunk gives the prior learner's
    state and predictions of one unpadded chunk, bit for bit."""
    rng = np.random.default_rng(3)
    X = np.stack([random_x(rng) for _ in range(40)])
    Y = np.asarray(jax.vmap(full_prior)(jnp.asarray(X))) * 0.9
    learner = with_prior(full_prior, norm_in)
    a, ya = learner.fit(learner.init(), X, Y, chunk=16)  # 40 = 16 + 16 + 8 and 8 padding
    b, yb = learner.fit(learner.init(), X, Y, chunk=40)
    assert int(a.n_data) == 40 and np.all(np.asarray(jlwpr.num_rfs(a)) > 0)
    for la, lb in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(la), np.asarray(lb))
    np.testing.assert_array_equal(np.asarray(ya), np.asarray(yb))


def test_bad_arguments_raise():
    base = jlwpr.lwpr(18, 6)
    with pytest.raises(ValueError):
        jlwpr.with_prior(base, lambda x: x, mode="other")
    with pytest.raises(ValueError, match="kappa"):
        jlwpr.lwpr(18, 6, kappa=-1.0)
    with pytest.raises(ValueError):
        jlwpr.with_prior(base, lambda x: x, jacobian="jachess")
    with pytest.raises(ValueError):
        dynamics.make_prior(dynamics.puma560(), "coriolis")
    learner = jlwpr.with_prior(base, lambda x: x[:3])  # wrong output size
    with pytest.raises(ValueError):
        learner.predict(learner.init(), np.zeros(18))


@pytest.mark.slow  # compile-heavy: the full prior's Jacobian vmapped over robots, and three single runs
def test_vmap_over_perturbed_priors_equals_separate_runs(robot, norm_in):
    keys = jax.random.split(jax.random.key(0), 3)
    robots = jax.vmap(lambda k: dynamics.perturb(robot, key=k, spread=0.1))(keys)
    X, Y = dynamics.sum_of_sines_stream(robot, 60, seed=1)
    ps = [jlwpr.make_params(18, 6, init_D=d, norm_in=norm_in, kappa=k)
          for d, k in ((0.5, 1.0), (1.0, 5.0), (2.0, 20.0))]
    params = jax.tree.map(lambda *a: jnp.stack(a), *ps)
    more = params._replace(kappa=params.kappa * 1.1)
    traces = []

    def run(r, p):
        traces.append(1)
        learner = jlwpr.with_prior(jlwpr.lwpr(18, 6, capacity_limit=32, reg_limit=2, active_limit=8),
                                   dynamics.make_prior(r, "full"))
        state, _ = learner.fit(learner.init(params=p), X, Y)
        return learner.predict(state, X[-1] + 0.05)[1].mean, jlwpr.num_rfs(state)

    batched = jax.jit(jax.vmap(run))
    y_b, n_b = batched(robots, params)
    batched(robots, more)
    assert len(traces) == 1  # one trace (one compilation) for all robots and hyperparameters
    single = jax.jit(run)
    for i in range(3):
        y_i, n_i = single(*jax.tree.map(lambda leaf, i=i: leaf[i], (robots, params)))
        np.testing.assert_allclose(y_b[i], y_i, rtol=1e-10, atol=1e-9)
        np.testing.assert_array_equal(n_b[i], n_i)


def _learning_curve(prior, mode, X, Y, epochs, norm):
    base = jlwpr.lwpr(18, Y.shape[1], capacity_limit=512, reg_limit=2, active_limit=32, init_D=2.0,
                      norm_in=norm, w_gen=0.2, init_alpha=10.0, kappa=10.0)
    learner = jlwpr.with_prior(base, prior, mode=mode)
    state = learner.init()
    Xtr, Ytr, Xte, Yte = X[::2], Y[::2], X[1::2], Y[1::2]
    evaluate = jax.jit(
        lambda s, xs: jax.lax.scan(lambda c, x: learner.predict(c, x), s, xs)[1].mean
    )
    errors = []
    for epoch in range(epochs + 1):
        if epoch:
            state, _ = learner.fit(state, Xtr, Ytr)
        # the jitted evaluation cannot grow the model: it runs at the limits
        test = evaluate(jlwpr.growth.at_limits(state), Xte)
        errors.append(np.mean((np.asarray(test) - Yte) ** 2, 0) / Yte.var(0))
    return np.array(errors)


@pytest.fixture(scope="module")
def stream(robot):
    X, Y = dynamics.sum_of_sines_stream(robot, 3000, seed=0)
    return X, Y, X.std(0)


OUTPUTS = {
    "joint2": pytest.param(slice(1, 2), id="joint2"),
    "all": pytest.param(slice(0, 6), id="all-joints", marks=pytest.mark.slow),
}


def _select(prior, outputs):
    return lambda x: prior(x)[outputs]


@pytest.mark.parametrize("outputs", OUTPUTS.values())
def test_learning_corrects_the_prior(model, stream, outputs):
    """Residual mode: the +10 % model's error falls well below the prior's own (test nMSE).

    Measured (all joints, 2000 training samples, 3 passes): 0.0102 -> 0.0002 on average.
    """
    X, Y, norm = stream
    Y = Y[:, outputs]
    prior = _select(dynamics.make_prior(model, "full"), outputs)
    prior_error = np.mean((np.asarray(jax.vmap(prior)(X[1::2])) - Y[1::2]) ** 2, 0) / Y[1::2].var(0)
    errors = _learning_curve(prior, "residual", X, Y, 3, norm)
    np.testing.assert_allclose(errors[0], prior_error, rtol=1e-9)
    assert np.all(errors[-1] < 0.2 * prior_error)


@pytest.mark.parametrize("outputs", OUTPUTS.values())
def test_taylor_priors_learn_and_the_full_prior_starts_better(model, stream, outputs):
    """Taylor mode: both priors improve; gravity-only starts far worse than the full prior.

    Measured (all joints, 2000 training samples, mean nMSE over passes 0..2): full 0.097 -> 0.036 -> 0.027, gravity
    0.87 -> 0.41 -> 0.16, against 0.010 for the +10 % model alone (see the README).
    """
    X, Y, norm = stream
    Y = Y[:, outputs]
    full = _select(dynamics.make_prior(model, "full"), outputs)
    grav = _select(dynamics.make_prior(model, "gravity"), outputs)
    full = _learning_curve(full, "taylor", X, Y, 2, norm).mean(1)
    grav = _learning_curve(grav, "taylor", X, Y, 2, norm).mean(1)
    assert grav[0] > 5 * full[0]
    assert full[-1] < 0.6 * full[0] and grav[-1] < 0.5 * grav[0]
    assert grav[-1] > full[-1]
