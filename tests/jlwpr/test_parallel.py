"""Outputs split into groups (`jlwpr.parallel.split_outputs`, `merge_outputs`, `fit_parallel`).

Oracle: the whole multi-output model fitted by `jlwpr.fit` (each output's RF set is
independent, so the groups must learn exactly what it learns).
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jlwpr
from tests.subprocess_run import run_python


def stream(n=300, n_out=4, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, 3))
    W = rng.normal(size=(3, n_out))
    Y = np.sin(2 * X) @ W + 0.3 * X[:, :1] ** 2
    return jnp.asarray(X), jnp.asarray(Y)


def model(n_out=4):
    return jlwpr.init(3, n_out, capacity_limit=24, active_limit=8, init_D=4.0, w_gen=0.3)


def growing_model():
    """Narrower RFs and room: in chunks of 100 of `stream`, 64 -> 128 slots, active set 8 -> 32."""
    return jlwpr.init(3, 4, capacity_limit=128, init_D=16.0, w_gen=0.3)


def assert_same(a, b):
    """Same config and model leaves (the search caches are derived: split and merge reset
    them)."""
    assert a.config == b.config
    a, b = a._replace(search=None), b._replace(search=None)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_merge_undoes_split():
    X, Y = stream()
    s, _ = jlwpr.fit(model(), X, Y)
    for g in (1, 2, 4):
        parts = jlwpr.parallel.split_outputs(s, g)
        assert parts.config.n_out == 4 // g and parts.store.f.shape[0] == g
        assert_same(jlwpr.parallel.merge_outputs(parts), s)


def test_groups_learn_what_the_whole_model_learns():
    X, Y = stream()
    whole, Yp = jlwpr.fit(model(), X, Y)
    parts = jlwpr.parallel.split_outputs(model(), 2)
    Yg = jnp.moveaxis(Y.reshape(len(Y), 2, 2), 1, 0)
    out, Ypg = jax.vmap(jlwpr.fit, in_axes=(0, None, 0))(parts, X, Yg)
    merged = jlwpr.parallel.merge_outputs(out)
    assert np.all(np.asarray(jlwpr.num_rfs(whole)) > 2)
    np.testing.assert_array_equal(jlwpr.num_rfs(merged), jlwpr.num_rfs(whole))
    np.testing.assert_allclose(jnp.moveaxis(Ypg, 0, 1).reshape(Y.shape), Yp, rtol=1e-12,
                               atol=1e-12)
    sizes = {k: max(getattr(merged.config, k), getattr(whole.config, k))
             for k in ("capacity", "max_reg", "active_size")}  # vmapped: at the limits
    np.testing.assert_allclose(jlwpr.growth.resize(merged, **sizes).store.f,
                               jlwpr.growth.resize(whole, **sizes).store.f, rtol=1e-12, atol=1e-12)
    q = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (50, 3)))
    np.testing.assert_allclose(jlwpr.predict(merged, q).mean, jlwpr.predict(whole, q).mean, rtol=1e-12,
                               atol=1e-12)


def test_fit_parallel_on_one_device_is_fit():
    X, Y = stream()
    a, Ya = jlwpr.parallel.fit_parallel(model(), X, Y, devices=jax.devices()[:1])
    b, Yb = jlwpr.fit(model(), X, Y)
    assert_same(a, b)
    np.testing.assert_array_equal(Ya, Yb)


def test_nan_target_is_skipped_by_its_group_only():
    X, Y = stream(n=40)
    Y = Y.at[5, 3].set(jnp.nan)
    parts = jlwpr.parallel.split_outputs(model(), 2)
    Yg = jnp.moveaxis(Y.reshape(len(Y), 2, 2), 1, 0)
    out, _ = jax.vmap(jlwpr.fit, in_axes=(0, None, 0))(parts, X, Yg)
    np.testing.assert_array_equal(out.n_skipped, [0, 1])
    merged = jlwpr.parallel.merge_outputs(out)
    assert int(merged.n_skipped) == 1 and int(merged.n_data) == 39


def test_invalid_splits_raise():
    s = model()
    with pytest.raises(ValueError, match="do not divide"):
        jlwpr.parallel.split_outputs(s, 3)
    with pytest.raises(ValueError, match="single model"):
        jlwpr.parallel.split_outputs(jlwpr.parallel.split_outputs(s, 2), 2)
    X, Y = stream()
    with pytest.raises(ValueError, match="shape"):
        jlwpr.parallel.fit_parallel(s, X, Y[:, :3])
    assert [jlwpr.parallel.groups_for(6, d) for d in (1, 2, 3, 4, 5, 6, 8)] == [1, 2, 3, 3, 3, 6, 6]
    assert jlwpr.parallel.groups_for(5, 2) == 1


@pytest.mark.integration
def test_fit_parallel_on_two_host_devices_equals_fit():
    """Two host devices, two groups of two outputs: the whole model's RFs, predictions and
    store, for a model of fixed sizes in one chunk and for one that grows between chunks
    (a resized state's arrays are placed on the groups' devices again)."""
    X, Y = stream()
    cases = {"model": 1024, "growing_model": 100}
    code = (
        "import json\n"
        "from dynamics.runtime import configure; configure()\n"
        "import jax, numpy as np\n"
        "assert jax.device_count() == 2, jax.devices()\n"
        "import jlwpr\n"
        "from tests.jlwpr import test_parallel as T\n"
        "X, Y = T.stream()\n"
        "out = {}\n"
        f"for name, chunk in {cases!r}.items():\n"
        "    s, Yp = jlwpr.parallel.fit_parallel(getattr(T, name)(), X, Y, chunk=chunk)\n"
        "    out[name] = dict(Yp=np.asarray(Yp).tolist(), f=np.asarray(s.store.f).tolist(),\n"
        "                     n=np.asarray(jlwpr.num_rfs(s)).tolist())\n"
        "print(json.dumps(out))\n"
    )
    got = json.loads(run_python(code, xla_flags="--xla_force_host_platform_device_count=2"))
    for name, chunk in cases.items():
        whole, Yp = jlwpr.fit(globals()[name](), X, Y, chunk=chunk)
        np.testing.assert_array_equal(got[name]["n"], jlwpr.num_rfs(whole))
        np.testing.assert_allclose(got[name]["Yp"], Yp, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got[name]["f"], whole.store.f, rtol=1e-12, atol=1e-12)
