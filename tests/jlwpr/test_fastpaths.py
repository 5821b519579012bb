"""The closed loop's fast paths equal the plain formulations: the all-slots prediction computed
column by column on the packed store, the cached linear models of the one-pass prediction, and
the prior learner's shared distance pass."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jlwpr
from jlwpr._src import kernels
from jlwpr._src import predict as P
from jlwpr._src import prior as PR
from jlwpr._src.store import layout
from jlwpr._src.update import update_impl


def linear_prior(x):
    A = jnp.arange(2 * x.shape[0], dtype=x.dtype).reshape(2, -1) / 10.0
    return jnp.tanh(A @ x)


def trained(dtype, n=300, seed=0, linear_cache=False):
    rng = np.random.default_rng(seed)
    st = jlwpr.init(4, 2, capacity_limit=64, active_limit=4, reg_limit=2, init_D=4.0, dtype=dtype,
                    linear_cache=linear_cache)
    X = rng.uniform(-1, 1, (n, 4)).astype(dtype)
    Y = np.stack([np.sin(2 * X[:, 0]) + X[:, 1], np.cos(X[:, 2]) * X[:, 3]], 1).astype(dtype)
    st, _ = jlwpr.fit(st, X, Y)
    return st, rng


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_all_slots_rows_equal_vmapped_rf_predict(dtype):
    if dtype == np.float64 and not jax.config.jax_enable_x64:
        pytest.skip("x64 disabled")
    st, rng = trained(dtype)
    cfg = st.config
    assert int(jlwpr.num_rfs(st).min()) > 4  # more RFs than the active set: the fallback path
    lay = layout(cfg)
    flat = lay.unpack(st.store)
    tol = 1e-5 if dtype == np.float32 else 1e-12
    for _ in range(5):
        x = jnp.asarray(rng.uniform(-1, 1, 4).astype(dtype))
        q = jax.vmap(kernels.distances, in_axes=(0, 0, 0, None, None))(
            st.rfs.c, st.rfs.D, st.rfs.active, x, cfg.diag_only
        )
        w = jnp.where(jnp.isfinite(q), jnp.exp(-0.5 * jnp.where(jnp.isfinite(q), q, 0.0)), 0.0)
        for cutoff in (0.0, 0.001):
            ref = P._combine(cfg, flat, w.reshape(-1), x, cutoff, cfg.n_out, cfg.capacity)
            got = P._combine_rows(cfg, st.store, w.reshape(-1), x, cutoff)
            for a, b in zip(ref, got, strict=True):
                np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=tol, atol=tol)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_cached_linear_models_equal_the_pls_projections(dtype):
    """rf.lin = (a, b) reproduces each RF's PLS prediction (docs/algorithm.md §4), and the one-pass
    prediction over them equals the confidence path's, which projects with U and P."""
    if dtype == np.float64 and not jax.config.jax_enable_x64:
        pytest.skip("x64 disabled")
    st, rng = trained(dtype, linear_cache=True)
    plain, _ = trained(dtype)  # the same model without the cache: same fields, empty lin
    assert plain.store.lin.shape[-1] == 0
    for a, b in zip(st.store[:4], plain.store[:4], strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    cfg = st.config
    flat = layout(cfg).unpack(st.store)
    live = np.asarray(flat.active)
    tol = 2e-5 if dtype == np.float32 else 1e-12
    for _ in range(5):
        x = jnp.asarray(rng.uniform(-1, 1, 4).astype(dtype))
        ref = jax.vmap(P.rf_predict, in_axes=(None, 0, None, None))(cfg, flat, x, 1.0)[0]
        got = flat.lin[:, 0] + jnp.sum(flat.lin[:, 1:] * (x - flat.c), axis=1)
        np.testing.assert_allclose(np.asarray(got)[live], np.asarray(ref)[live], rtol=tol,
                                   atol=tol)
        for cutoff in (0.0, 0.001, 0.3):
            one_pass = P.predict_store(cfg, st.store, x, cutoff, dense=False, conf=False)
            rows = P.predict_store(cfg, st.store, x, cutoff, dense=True, conf=True)
            np.testing.assert_allclose(np.asarray(one_pass[0]), np.asarray(rows[0]), rtol=tol,
                                       atol=tol)
            np.testing.assert_array_equal(np.asarray(one_pass[2]), np.asarray(rows[2]))


def test_with_rfs_recomputes_the_linear_models():
    st, rng = trained(np.float32, linear_cache=True)
    edited = st.with_rfs(st.rfs._replace(beta=2.0 * st.rfs.beta, beta0=st.rfs.beta0 - 0.5))
    for _ in range(3):
        x = jnp.asarray(rng.uniform(-1, 1, 4).astype(np.float32))
        a = jlwpr.predict(edited, x, cutoff=0.0).mean
        b = jlwpr.predict(edited, x, cutoff=0.0, conf=True, dense=True).mean
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=2e-5)
        assert not np.allclose(np.asarray(a), np.asarray(jlwpr.predict(st, x, cutoff=0.0).mean))


@pytest.mark.parametrize("linear_cache", [False, True])
def test_prior_learner_shared_distances_equal_separate_steps(linear_cache):
    # few RFs: the prior creates some
    st, rng = trained(np.float32, n=40, seed=1, linear_cache=linear_cache)
    learner = jlwpr.with_prior(jlwpr.lwpr(4, 2), linear_prior)
    st = st._replace(params=st.params._replace(kappa=jnp.asarray(2.0, st.params.kappa.dtype)))

    @jax.jit
    def ref_predict(s, x):
        s = PR.create_from_prior(s, x, linear_prior)
        return P.predict_one(s, x, 0.0, False)[0], s

    @jax.jit
    def ref_update(s, x, y):
        return update_impl(PR.create_from_prior(s, x, linear_prior), x, y)[0]

    for _ in range(20):
        x = jnp.asarray(rng.uniform(-1.5, 1.5, 4).astype(np.float32))
        y = jnp.asarray(rng.normal(size=2).astype(np.float32))
        # reference: the public creation, then a prediction / update computing its own distances
        # reference: the public creation, then the confidence path's prediction (PLS
        # projections of every RF); the learner adds the new RFs to one pass's sums instead
        yp_ref, s_ref = ref_predict(st, x)
        s_new, yp = learner.predict(st, x, cutoff=0.0)
        yp = yp.mean
        for a, b in zip(s_new.store, s_ref.store, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_allclose(np.asarray(yp), np.asarray(yp_ref), rtol=2e-5, atol=2e-5)
        s_ref2 = ref_update(s_new, x, y)
        st, _ = learner.update(s_new, x, y)
        # the same operations; the two programs are fused differently (an ulp here and there)
        # (the search caches differ: the reference's update keeps its own)
        model, ref_model = st._replace(search=None), s_ref2._replace(search=None)
        for a, b in zip(jax.tree_util.tree_leaves(model), jax.tree_util.tree_leaves(ref_model),
                        strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("capacity", [2, 50, 96, 1500])
def test_slot_sums_equal_numpy(capacity):
    """The one-pass sums (q_min, Σ w, Σ w ŷ_k) per output against numpy, with empty and
    untrustworthy slots, an output without RFs and three cutoffs."""
    dtype = np.float64 if jax.config.jax_enable_x64 else np.float32
    rng = np.random.default_rng(capacity)
    st = jlwpr.init(4, 3, capacity_limit=capacity, active_limit=2, reg_limit=2, dtype=dtype,
                    linear_cache=True)
    st = jlwpr.growth.resize(st, capacity=capacity)  # the store at its ceiling (init starts smaller)
    K, rfs = st.config.capacity, st.rfs
    active = rng.uniform(size=rfs.active.shape) < 0.7
    active[1] = False  # an output without RFs: q_min = inf and both sums 0
    st = st.with_rfs(rfs._replace(
        active=jnp.asarray(active), trustworthy=jnp.asarray(rng.uniform(size=active.shape) < 0.8),
        c=jnp.asarray(rng.uniform(-1, 1, rfs.c.shape).astype(dtype)),
        D=jnp.asarray(rng.uniform(0.5, 8.0, rfs.D.shape).astype(dtype)),
        beta0=jnp.asarray(rng.normal(size=rfs.beta0.shape).astype(dtype)),
        mean_x=jnp.asarray(rng.uniform(-1, 1, rfs.mean_x.shape).astype(dtype)),
        # two trusted PLS directions, so that the linear models have slopes
        n_reg=jnp.full_like(rfs.n_reg, 2), n_data=jnp.full_like(rfs.n_data, 100.0),
        beta=jnp.asarray(rng.normal(size=rfs.beta.shape).astype(dtype)),
        U=jnp.asarray(rng.normal(size=rfs.U.shape).astype(dtype)),
        P=jnp.asarray(rng.normal(size=rfs.P.shape).astype(dtype))))
    f = layout(st.config).unpack(st.store)
    c, D, lin = (np.asarray(a, np.float64).reshape(3, K, -1) for a in (f.c, f.D, f.lin))
    live = np.asarray(f.active).reshape(3, K)
    trust = np.asarray(f.trustworthy).reshape(3, K)
    assert np.all(np.abs(lin[..., 1:]).sum(-1)[live] > 0)
    tol = 1e-12 if dtype == np.float64 else 2e-5
    for cutoff in (0.0, 0.001, 0.2):
        x = rng.uniform(-1, 1, 4).astype(dtype)
        dx = x[None, None, :] - c
        q = np.where(live, np.sum(D * dx * dx, -1), np.inf)
        w = np.where(live, np.exp(-0.5 * np.where(live, q, 0.0)), 0.0)
        wc = np.where(trust & (w > cutoff), w, 0.0)
        yk = lin[..., 0] + np.sum(lin[..., 1:] * dx, -1)
        want = (q.min(1), wc.sum(1), (wc * yk).sum(1))
        got = P.slot_sums(st.config, st.store, jnp.asarray(x), jnp.asarray(cutoff, dtype))
        assert np.isinf(float(got[0][1])) and float(got[1][1]) == 0.0
        for g, r in zip(got, want, strict=True):
            np.testing.assert_allclose(np.asarray(g), r, rtol=tol, atol=tol)
