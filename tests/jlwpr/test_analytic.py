"""Analytic oracles: linear functions, least squares, metric derivatives, Jacobian, seeded RFs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jlwpr
from jlwpr._src import kernels, metric
from tests.jlwpr.datasets import cross_data

F64 = jnp.float64


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def test_linear_1d_learned_exactly_by_one_rf():
    """A wide RF learns y = a x + b exactly in 1-D (PLS with R = N = 1)."""
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (3000, 1))
    Y = 1.7 * X[:, 0] - 0.4
    s = jlwpr.init(1, 1, init_D=1e-6, capacity_limit=8, init_lambda=0.99, final_lambda=0.99, dtype=F64)
    s, _ = jlwpr.fit(s, X, Y)
    assert int(jlwpr.num_rfs(s)[0]) == 1
    Xt = np.linspace(-1, 1, 101)[:, None]
    np.testing.assert_allclose(
        np.asarray(jlwpr.predict(s, Xt).mean)[:, 0], 1.7 * Xt[:, 0] - 0.4, atol=1e-10
    )
    _, J = jlwpr.predict_jacobian(s, Xt[3])
    np.testing.assert_allclose(J, [[1.7]], atol=1e-10)


def test_linear_nd_learned_by_one_rf():
    """In 3-D a single wide RF grows to R = N directions and fits a linear function closely.

    Incremental PLS is not exact in N ≥ 2 (directions move while statistics accumulate, as in
    the reference); the residual error is a small fraction of the signal.
    """
    rng = np.random.default_rng(1)
    a = np.array([1.5, -2.0, 0.7])
    X = rng.uniform(-1, 1, (20000, 3))
    Y = X @ a + 0.3
    s = jlwpr.init(3, 1, init_D=1e-6, capacity_limit=8, dtype=F64)
    s, _ = jlwpr.fit(s, X, Y)
    assert int(jlwpr.num_rfs(s)[0]) == 1 and int(s.rfs.n_reg[0, 0]) == 3
    Xt = rng.uniform(-1, 1, (200, 3))
    err = np.abs(np.asarray(jlwpr.predict(s, Xt).mean)[:, 0] - (Xt @ a + 0.3))
    assert err.max() < 0.02 * np.std(Y)


def test_pls_full_rank_matches_least_squares():
    """With R = N, w ≡ 1 and no forgetting, the RF's local model is the least-squares fit."""
    rng = np.random.default_rng(2)
    X = rng.uniform(-1, 1, (20000, 2))
    sigma = 0.3
    Y = X @ np.array([1.5, -2.0]) + 0.3 + sigma * rng.standard_normal(20000)
    s = jlwpr.init(
        2, 1, init_D=1e-12, update_D=False, capacity_limit=4, init_lambda=1.0, final_lambda=1.0, dtype=F64
    )
    s, _ = jlwpr.fit(s, X, Y)
    assert int(s.rfs.n_reg[0, 0]) == 2
    X, Y = X[1:], Y[1:]  # the creating sample does not train the RF (docs/algorithm.md §5.1)
    A = np.c_[X, np.ones(len(X))]
    coef = np.linalg.lstsq(A, Y, rcond=None)[0]
    Xt = rng.uniform(-1, 1, (200, 2))
    p = np.asarray(jlwpr.predict(s, Xt).mean)[:, 0]
    # statistical agreement: well inside the noise level (standard error ≈ 0.004)
    assert np.abs(p - np.c_[Xt, np.ones(200)] @ coef).max() < 0.05 * sigma
    # the intercept at the weighted mean is the weighted mean of y exactly
    np.testing.assert_allclose(float(s.rfs.beta0[0, 0]), Y.mean(), rtol=1e-9)
    np.testing.assert_allclose(np.asarray(s.rfs.mean_x[0, 0]), X.mean(0), atol=1e-12)


def _w_of_M(M, dx, kind, diag):
    D = M * M if diag else M.T @ M
    return kernels.kernel(kernels.distance(D, dx, diag), kind)[0]


def _J2_of_M(M, gp, diag):
    D = M * M if diag else M.T @ M
    return gp * jnp.sum(D * D)


@pytest.mark.parametrize("diag", [True, False])
@pytest.mark.parametrize("kind", ["gaussian", "bisquare"])
def test_dist_derivatives_match_autodiff(diag, kind):
    """∂w/∂M, ∂J2/∂M and the second derivatives equal jax.grad / jax.hessian (docs/algorithm.md §3.2c)."""
    rng = np.random.default_rng(3)
    N = 3
    M = np.triu(rng.uniform(0.5, 1.5, (N, N))) if not diag else rng.uniform(0.5, 1.5, N)
    M = jnp.asarray(M)
    dx = jnp.asarray(rng.uniform(-0.3, 0.3, N))
    gp = 0.01
    D = M * M if diag else M.T @ M
    q = kernels.distance(D, dx, diag)
    _, dwdq, ddwdqdq = kernels.kernel(q, kind)
    dwdM, dJ2dM, ddwdMdM, ddJ2dMdM = metric.dist_derivatives(M, D, dx, dwdq, ddwdqdq, gp, diag)
    mask = jnp.ones_like(M) if diag else jnp.triu(jnp.ones_like(M))
    g_w = jax.grad(_w_of_M)(M, dx, kind, diag) * mask
    g_J2 = jax.grad(_J2_of_M)(M, gp, diag) * mask
    n = M.size
    h_w = jnp.diag(jax.hessian(_w_of_M)(M, dx, kind, diag).reshape(n, n)).reshape(M.shape) * mask
    h_J2 = jnp.diag(jax.hessian(_J2_of_M)(M, gp, diag).reshape(n, n)).reshape(M.shape) * mask
    for got, want in [(dwdM, g_w), (dJ2dM, g_J2), (ddwdMdM, h_w), (ddJ2dMdM, h_J2)]:
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("diag", [True, False])
def test_metric_gradient_matches_grad_of_cost_on_frozen_rf(diag):
    """dJ/dM of the update equals jax.grad of the per-sample cost on a frozen RF.

    With fresh memory terms (H = r = 0) the cost of docs/algorithm.md §3.2c reduces to
    J(M) = (E' + w e_cv²)/(W' + w) + (w/W) γ' Σ D_ij², w = w(M), with the statistics E', W'
    before the sample frozen; its gradient is the reference's (w/W) ∂J2/∂M + (dJ1/dw) ∂w/∂M.
    """
    X, Y = cross_data("C", 0)
    kw = dict(init_D=25.0, init_alpha=250.0, w_gen=0.2, diag_only=diag, meta=not diag, penalty=1e-2)
    s = jlwpr.init(2, 1, capacity_limit=64, dtype=F64, **kw)
    s, _ = jlwpr.fit(s, X[:3000], Y[:3000])
    cfg, p = s.config, s.params
    k = int(np.argmax(np.asarray(s.rfs.n_data[0, :, 0])))
    rf = jax.tree_util.tree_map(lambda a: a[0, k], s.rfs)
    rf = rf._replace(H=jnp.zeros_like(rf.H), r=jnp.zeros_like(rf.r))
    x = rf.c + 0.05
    D = rf.D
    dx = x - rf.c
    w, dwdq, ddwdqdq = kernels.kernel(kernels.distance(D, dx, diag), cfg.kernel)
    e_cv, e = 0.2, 0.15
    s_post = jnp.asarray([0.05, -0.02])
    g = metric.metric_gradient(cfg, p, rf, x, w, dwdq, ddwdqdq, e_cv, e, s_post)
    assert bool(g.ok[0])
    W = rf.sum_w[0]
    iE = int(rf.n_reg) - 1 if float(rf.n_data[int(rf.n_reg) - 1]) > 4 else int(rf.n_reg) - 2
    E = rf.sum_e_cv2[iE]
    E_prev, W_prev = E - w * e_cv**2, W - w
    gp = p.penalty / 2

    def J(M):
        ww = _w_of_M(M, dx, cfg.kernel, diag)
        return (E_prev + ww * e_cv**2) / (W_prev + ww) + (w / W) * _J2_of_M(M, gp, diag)

    mask = jnp.ones_like(rf.M) if diag else jnp.triu(jnp.ones_like(rf.M))
    np.testing.assert_allclose(g.grad, jax.grad(J)(rf.M) * mask, rtol=1e-9, atol=1e-14)


def _numpy_predict_and_jacobian(s, x, cutoff):
    """docs/algorithm.md §4 formulas, written independently with NumPy (one output)."""
    r = jax.tree_util.tree_map(lambda a: np.asarray(a[0]), s.rfs)
    cfg = s.config
    N = cfg.n_in
    xn = np.asarray(x) / np.asarray(s.params.norm_in)
    sw, swy, sdw, sydw_wdy = 0.0, 0.0, np.zeros(N), np.zeros(N)
    for k in np.flatnonzero(r.active):
        D = np.diag(r.D[k]) if cfg.diag_only else r.D[k]
        dx = xn - r.c[k]
        w = np.exp(-0.5 * dx @ D @ dx)
        if not (w > cutoff and r.trustworthy[k]):
            continue
        R = int(r.n_reg[k])
        if r.n_data[k, R - 1] <= 2 * N:
            R -= 1
        z = xn - r.mean_x[k]
        dz = np.eye(N)
        y = r.beta0[k]
        slope = np.zeros(N)
        for j in range(R):
            sj = r.U[k, j] @ z
            dsj = dz @ r.U[k, j]
            y += r.beta[k, j] * sj
            slope += r.beta[k, j] * dsj
            z = z - r.P[k, j] * sj
            dz = dz - np.outer(dsj, r.P[k, j])
        dwdx = 2 * (-0.5 * w) * D @ dx
        sw += w
        swy += w * y
        sdw += dwdx
        sydw_wdy += y * dwdx + w * slope
    yp = swy / sw
    J = (sydw_wdy - yp * sdw) / sw
    no = float(s.params.norm_out[0])
    return no * yp, no * J / np.asarray(s.params.norm_in)


@pytest.mark.parametrize("diag", [True, False])
def test_jacobian_matches_spec_formula_and_finite_differences(diag):
    """Autodiff Jacobian = docs/algorithm.md §4 formula (independent NumPy code) = central differences."""
    X, Y = cross_data("B", 1)
    s = jlwpr.init(
        2,
        1,
        capacity_limit=128,
        init_D=50.0,
        init_alpha=250.0,
        w_gen=0.2,
        diag_only=diag,
        norm_in=[2.0, 0.5],
        norm_out=3.0,
        dtype=F64,
    )
    X = X * np.array([2.0, 0.5])
    s, _ = jlwpr.fit(s, X[:8000], 3.0 * Y[:8000])
    rng = np.random.default_rng(5)
    for x in rng.uniform(-0.8, 0.8, (5, 2)) * np.array([2.0, 0.5]):
        yp, J = jlwpr.predict_jacobian(s, x, cutoff=0.001)
        y_ref, J_ref = _numpy_predict_and_jacobian(s, x, 0.001)
        np.testing.assert_allclose(float(yp[0]), y_ref, rtol=1e-10)
        np.testing.assert_allclose(np.asarray(J[0]), J_ref, rtol=1e-8, atol=1e-10)
        h = 1e-6
        fd = [
            (
                jlwpr.predict(s, x + h * e, dense=True).mean[0]
                - jlwpr.predict(s, x - h * e, dense=True).mean[0]
            )
            / (2 * h)
            for e in np.eye(2)
        ]
        np.testing.assert_allclose(np.asarray(J[0]), np.asarray(fd), rtol=1e-5, atol=1e-6)
        # the cached linear models agree with the PLS projections of the confidence path
        for dense in (False, True):
            yp2 = jlwpr.predict(s, x, cutoff=0.001, conf=True, dense=dense).mean
            np.testing.assert_allclose(np.asarray(yp2), np.asarray(yp), rtol=1e-12)


@pytest.mark.parametrize("n_in", [1, 3])
@pytest.mark.parametrize("diag", [True, False])
def test_given_linear_model_rf_is_exact_at_birth(n_in, diag):
    """``add_rf`` with a slope: the RF predicts b + gᵀ(x − c) exactly and its Jacobian is g (docs/algorithm.md §9)."""
    rng = np.random.default_rng(6)
    norm_in = rng.uniform(0.5, 2.0, n_in)
    s = jlwpr.init(
        n_in,
        2,
        capacity_limit=8,
        init_D=0.5,
        diag_only=diag,
        norm_in=norm_in,
        norm_out=[2.0, 0.7],
        kappa=5.0,
        dtype=F64,
    )
    c = rng.uniform(-1, 1, n_in)
    b = 0.37
    g = rng.standard_normal(n_in)
    s = jlwpr.model.add_rf(s, c, b, g, output=1)
    assert np.asarray(jlwpr.num_rfs(s)).tolist() == [0, 1]
    assert bool(s.rfs.trustworthy[1, 0])
    for x in c + rng.uniform(-0.5, 0.5, (5, n_in)):
        yp, J = jlwpr.predict_jacobian(s, x)
        np.testing.assert_allclose(float(yp[1]), b + g @ (x - c), rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.asarray(J[1]), g, rtol=0, atol=1e-9)
        assert float(yp[0]) == 0.0
    # a zero slope gives the reference's default direction e1 with beta1 = 0
    s0 = jlwpr.model.add_rf(s, c, b, np.zeros(n_in), output=0)
    yp, J = jlwpr.predict_jacobian(s0, c + 0.1)
    np.testing.assert_allclose(float(yp[0]), b, atol=1e-12)
    np.testing.assert_allclose(np.asarray(J[0]), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(s0.rfs.U[0, 0, 0]), np.eye(n_in)[0])


def test_seeded_rf_keeps_its_model_under_consistent_data():
    """Samples drawn from the given linear model leave the seeded RF's prediction unchanged."""
    rng = np.random.default_rng(7)
    c, b, g = np.array([0.2, -0.1]), 0.5, np.array([1.0, -2.0])
    s = jlwpr.init(2, 1, capacity_limit=8, init_D=1e-4, w_gen=1e-6, kappa=10.0, dtype=F64)
    s = jlwpr.model.add_rf(s, c, b, g)
    X = c + rng.uniform(-0.3, 0.3, (500, 2))
    s, yp = jlwpr.fit(s, X, b + (X - c) @ g)
    assert int(jlwpr.num_rfs(s)[0]) == 1
    Xt = c + rng.uniform(-0.3, 0.3, (20, 2))
    # incremental PLS moves u slightly towards Σ_x g (docs/algorithm.md §3.2b), so not to machine precision
    yp = np.asarray(jlwpr.predict(s, Xt).mean)[:, 0]
    np.testing.assert_allclose(yp, b + (Xt - c) @ g, atol=0.05)
