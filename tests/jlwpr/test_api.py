"""API behaviour: validation, determinism, save/load, capacity, NaN, dtypes, vmap, outputs."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jlwpr
from tests.jlwpr.datasets import CONFIGS, cross, cross_data, cross_grid, nmse

F32, F64 = jnp.float32, jnp.float64


def _leaves_equal(a, b) -> bool:
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    return len(la) == len(lb) and all(
        x.dtype == y.dtype and np.array_equal(np.asarray(x), np.asarray(y), equal_nan=True)
        for x, y in zip(la, lb, strict=True)
    )


@pytest.fixture(scope="module")
def stream():
    X, Y = cross_data("B", 0)
    return X[:4000], Y[:4000]


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(w_gen=-0.1),
        dict(w_gen=1.5),
        dict(w_prune=0.0),
        dict(init_D=-1.0),
        dict(init_D=np.array([[1.0, 2.0], [2.0, 1.0]]), diag_only=False),  # not SPD
        dict(init_D=np.array([[1.0, 0.5], [0.0, 1.0]]), diag_only=False),  # not symmetric
        dict(init_D=np.array([[2.0, 0.5], [0.5, 2.0]])),  # diag_only needs a diagonal D
        dict(init_D=np.ones(3)),
        dict(init_alpha=-1.0),
        dict(init_alpha=np.ones(2), diag_only=False),
        dict(penalty=float("nan")),
        dict(init_lambda=1.2),
        dict(final_lambda=0.0),
        dict(tau_lambda=-0.1),
        dict(init_S2=0.0),
        dict(meta_rate=float("inf")),
        dict(add_threshold=0.0),
        dict(norm_in=[1.0, 0.0]),
        dict(norm_out=[1.0, 1.0]),
        dict(kernel="triangle"),
        dict(capacity=1),
        dict(max_reg=3),
        dict(prune="random"),
        dict(nonsense=1.0),
    ],
)
def test_invalid_hyperparameters_raise(kwargs):
    with pytest.raises(ValueError):
        jlwpr.init(2, 1, **kwargs)


def test_valid_init_D_forms():
    d = jlwpr.init(2, 1, init_D=4.0)
    np.testing.assert_allclose(d.params.init_M, [2.0, 2.0])
    v = jlwpr.init(2, 1, init_D=[4.0, 9.0])
    np.testing.assert_allclose(v.params.init_M, [2.0, 3.0])
    D = np.array([[4.0, 1.0], [1.0, 3.0]])
    f = jlwpr.init(2, 1, init_D=D, diag_only=False)
    M = np.asarray(f.params.init_M)
    np.testing.assert_allclose(M.T @ M, D, rtol=1e-6)
    assert M[1, 0] == 0.0


def test_bad_sample_shapes_raise():
    s = jlwpr.init(2, 1)
    with pytest.raises(ValueError):
        jlwpr.update(s, jnp.zeros(3), jnp.zeros(1))
    with pytest.raises(ValueError):
        jlwpr.predict(s, jnp.zeros((4, 3)))


def test_determinism(stream):
    X, Y = stream
    s = jlwpr.init(2, 1, capacity_limit=96, **CONFIGS["B"])
    a, ya = jlwpr.fit(s, X, Y)
    b, yb = jlwpr.fit(s, X, Y)
    assert np.all(np.isfinite(np.asarray(ya)))
    assert _leaves_equal(a, b) and np.array_equal(ya, yb)


def _same_sizes(a, b):
    """``a`` and ``b`` resized to the larger of each of their sizes, without their search
    caches (derived): leaves comparable."""
    sizes = {k: max(getattr(a.config, k), getattr(b.config, k))
             for k in ("capacity", "max_reg", "active_size")}
    return (jlwpr.growth.resize(s, **sizes)._replace(search=None) for s in (a, b))


def test_update_equals_fit(stream):
    X, Y = stream
    s = jlwpr.init(2, 1, capacity_limit=96, **CONFIGS["B"])
    a, _ = jlwpr.fit(s, X[:300], Y[:300])
    b = s
    for x, y in zip(X[:300], Y[:300], strict=True):
        b, _ = jlwpr.update(b, x, y[None])  # grows step by step, as fit between chunks
    np.testing.assert_array_equal(jlwpr.num_rfs(a), jlwpr.num_rfs(b))
    a, b = _same_sizes(a, b)
    for la, lb in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(la), np.asarray(lb), rtol=1e-9, atol=1e-12)


def test_padded_chunk_rows_change_nothing(stream):
    """The last chunk's padding rows are skipped by a branch (`update.scan_valid`): a stream
    cut into padded chunks gives the state and predictions of one unpadded chunk, bit for bit
    (the oracle: the same stream with no padding; the two runs grow after different chunks, so
    they are compared at the same sizes)."""
    X, Y = stream
    s = jlwpr.init(2, 1, capacity_limit=96, **CONFIGS["B"])
    a, ya = jlwpr.fit(s, X[:300], Y[:300], chunk=128)  # 300 = 128 + 128 + 44 and 84 padding
    b, yb = jlwpr.fit(s, X[:300], Y[:300], chunk=300)
    assert ya.shape == (300, 1) and int(a.n_data) == 300 and int(a.n_skipped) == 0
    assert _leaves_equal(*_same_sizes(a, b)) and np.array_equal(ya, yb)


def test_save_load_bit_identical_and_continues(tmp_path, stream):
    X, Y = stream
    s = jlwpr.init(2, 1, capacity_limit=96, **CONFIGS["A"])
    s, _ = jlwpr.fit(s, X[:2000], Y[:2000])
    path = tmp_path / "model.npz"
    jlwpr.save(path, s)
    r = jlwpr.load(path)
    assert r.config == s.config and _leaves_equal(r, s)
    a, ya = jlwpr.fit(s, X[2000:], Y[2000:])
    b, yb = jlwpr.fit(r, X[2000:], Y[2000:])
    assert _leaves_equal(a, b) and np.array_equal(ya, yb)


def test_load_reads_format_1_files(tmp_path, stream):
    """A file written before ``linear_cache`` (format 1: no ``store.lin`` leaf)."""
    X, Y = stream
    s, _ = jlwpr.fit(jlwpr.init(2, 1, capacity_limit=96, **CONFIGS["A"]), X[:1000], Y[:1000])
    path = tmp_path / "model.npz"
    jlwpr.save(path, s)
    with np.load(path) as f:
        meta = json.loads(str(f["__meta__"]))
        arrays = {k: f[k] for k in f.files if k != "__meta__"}
    names = [n for n, k in meta.pop("fields") for _ in range(k)]
    newer = ("n_capped", "n_rejected", "search")  # fields format 1 did not have either
    end = names.index("params") + len(jlwpr.LWPRParams._fields)  # nor kappa, metric_rate
    old = [arrays[f"leaf_{i:04d}"] for i, name in enumerate(names)
           if i != 4 and name not in newer and i not in (end - 2, end - 1)]  # 4: store.lin
    meta.update(format_version=1, n_leaves=len(old))
    v1 = tmp_path / "v1.npz"
    np.savez(v1, __meta__=np.asarray(json.dumps(meta)),
             **{f"leaf_{i:04d}": a for i, a in enumerate(old)})
    r = jlwpr.load(v1)
    assert not bool(r.search.valid)  # the derived search cache starts afresh
    assert r.config == s.config and _leaves_equal(r._replace(search=s.search), s)
    meta.update(format_version=7)
    np.savez(v1, __meta__=np.asarray(json.dumps(meta)),
             **{f"leaf_{i:04d}": a for i, a in enumerate(old)})
    with pytest.raises(ValueError, match="format 7"):
        jlwpr.load(v1)


def test_capacity_overflow_refuses_and_keeps_rfs(stream):
    X, Y = stream
    s = jlwpr.init(2, 1, capacity_limit=6, **CONFIGS["B"])
    s1, _ = jlwpr.fit(s, X[:200], Y[:200])
    assert int(jlwpr.num_rfs(s1)[0]) == 6 and int(s1.n_refused[0]) > 0
    s2, _ = jlwpr.fit(s1, X[200:2000], Y[200:2000])
    assert int(jlwpr.num_rfs(s2)[0]) == 6 and int(s2.n_refused[0]) > int(s1.n_refused[0])
    np.testing.assert_array_equal(s2.rfs.c, s1.rfs.c)  # centres are never overwritten
    assert np.all(np.isfinite(np.asarray(jlwpr.predict(s2, cross_grid()[0]).mean)))
    full = jlwpr.model.add_rf(s2, jnp.zeros(2), 1.0)
    assert int(full.n_refused[0]) == int(s2.n_refused[0]) + 1


@pytest.mark.parametrize("bad", ["x", "y", "inf"])
def test_non_finite_sample_is_skipped(stream, bad):
    X, Y = stream
    s = jlwpr.init(2, 1, capacity_limit=96, **CONFIGS["B"])
    s, _ = jlwpr.fit(s, X[:500], Y[:500])
    x, y = jnp.asarray(X[500]), jnp.asarray(Y[500:501])
    if bad == "x":
        x = x.at[0].set(jnp.nan)
    elif bad == "y":
        y = y.at[0].set(jnp.nan)
    else:
        x = x.at[1].set(jnp.inf)
    t, yp = jlwpr.update(s, x, y)
    assert int(t.n_skipped) == 1 and int(t.n_data) == int(s.n_data)
    assert _leaves_equal(t._replace(n_skipped=s.n_skipped), s)
    assert np.all(np.isfinite(np.asarray(yp)))
    # inside fit as well
    Xb = X[:50].copy()
    Xb[10, 0] = np.nan
    u, _ = jlwpr.fit(s, Xb, Y[:50])
    assert int(u.n_skipped) == 1 and int(u.n_data) == int(s.n_data) + 49


def test_float32_and_float64_agree(stream):
    X, Y = stream
    G, YT = cross_grid()
    out = {}
    with jax.enable_x64(True):
        for dt in (F32, F64):
            s = jlwpr.init(2, 1, capacity_limit=96, dtype=dt, **CONFIGS["B"])
            s, yp = jlwpr.fit(s, X, Y)
            assert yp.dtype == dt and s.rfs.M.dtype == dt
            p = np.asarray(jlwpr.predict(s, G).mean, np.float64)[:, 0]
            out[dt] = (p, int(jlwpr.num_rfs(s)[0]), nmse(YT, p))
    (p32, n32, e32), (p64, n64, e64) = out[F32], out[F64]
    assert abs(n32 - n64) <= 2
    assert abs(e32 - e64) <= 0.1 * e64
    assert np.median(np.abs(p32 - p64)) < 1e-3


def test_vmap_over_hyperparameters_equals_separate_runs(stream):
    X, Y = stream
    X, Y = X[:2000], Y[:2000]
    values = [(0.1, 25.0, 100.0), (0.2, 50.0, 250.0), (0.3, 80.0, 500.0)]
    ps = [jlwpr.make_params(2, 1, w_gen=w, init_D=d, init_alpha=a) for w, d, a in values]
    P = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *ps)

    def run(p):
        return jlwpr.fit(jlwpr.init(2, 1, capacity_limit=96, params=p), X, Y)

    S, _ = jax.jit(jax.vmap(run))(P)  # traced: runs at the limits
    for i, p in enumerate(ps):
        s, _ = run(p)  # eager: grows
        np.testing.assert_array_equal(jlwpr.num_rfs(s), jlwpr.num_rfs(S)[i])
        si = jax.tree_util.tree_map(lambda a, i=i: a[i], S)
        si, s = _same_sizes(si, s)
        for la, lb in zip(jax.tree_util.tree_leaves(si), jax.tree_util.tree_leaves(s), strict=True):
            np.testing.assert_allclose(np.asarray(la), np.asarray(lb), rtol=1e-9, atol=1e-12)


def _traces_of(*calls):
    """The names of the functions JAX traced during each of ``calls``, counted by its public
    trace events (``jax.monitoring``): a list per call."""
    traced = []

    def listen(event, duration, **kwargs):
        if event == "/jax/core/compile/jaxpr_trace_duration":
            traced.append(kwargs.get("fun_name"))

    out = []
    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        for call in calls:
            call()
            out.append(list(traced))
            traced.clear()
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    return out


def test_numeric_hyperparameters_do_not_retrace(stream):
    """The first fit traces (its chunk length is used by no other test), the second, with other
    numbers, traces nothing."""
    X, Y = stream
    a = jlwpr.init(2, 1, capacity_limit=32, w_gen=0.1)
    b = jlwpr.init(2, 1, capacity_limit=32, w_gen=0.3, init_D=80.0, penalty=1e-3)
    first, second = _traces_of(lambda: jlwpr.fit(a, X[:100], Y[:100], chunk=37),
                               lambda: jlwpr.fit(b, X[:100], Y[:100], chunk=37))
    assert first, "the listener saw no trace of the first fit"
    assert second == []


def test_short_streams_share_a_compiled_chunk(stream):
    """A stream shorter than a chunk is padded to the next power of two (`grow.fit_chunked`):
    fits of 70 and 120 samples both run a 128-row chunk, so the second traces no chunk (the
    capacity 44 is this test's alone, allocated at its limits so that no size grows in
    between)."""
    X, Y = stream
    s = jlwpr.growth.at_limits(jlwpr.init(2, 1, capacity_limit=44, **CONFIGS["B"]))
    out = {}
    first, second = _traces_of(lambda: out.update(a=jlwpr.fit(s, X[:70], Y[:70])),
                               lambda: out.update(b=jlwpr.fit(out["a"][0], X[70:190], Y[70:190])))
    assert "fit_chunk" in first, "the listener saw no trace of the first fit's chunk"
    assert "fit_chunk" not in second
    (_, ya), (b, yb) = out["a"], out["b"]
    assert ya.shape == (70, 1) and yb.shape == (120, 1) and int(b.n_data) == 190


def test_outputs_are_independent(stream):
    X, Y = stream
    X, Y = X[:2000], Y[:2000]
    Y2 = np.stack([Y, 2.0 - 3.0 * Y], 1)
    s2, yp2 = jlwpr.fit(jlwpr.init(2, 2, capacity_limit=96, **CONFIGS["B"]), X, Y2)
    for d in range(2):
        s1, yp1 = jlwpr.fit(jlwpr.init(2, 1, capacity_limit=96, **CONFIGS["B"]), X, Y2[:, d])
        np.testing.assert_array_equal(jlwpr.num_rfs(s1)[0], jlwpr.num_rfs(s2)[d])
        np.testing.assert_allclose(yp1[:, 0], yp2[:, d], rtol=1e-9, atol=1e-12)


def test_named_optax_metric_optimizer(stream):
    X, Y = stream
    s = jlwpr.init(2, 1, capacity_limit=96, metric_optimizer="sgd", metric_rate=5.0, **CONFIGS["B"])
    s, _ = jlwpr.fit(s, X, Y)
    G, YT = cross_grid()
    assert nmse(YT, np.asarray(jlwpr.predict(s, G).mean)[:, 0]) < 0.2
    M = np.asarray(s.rfs.M[0])[np.asarray(s.rfs.active[0])]
    assert np.all(np.isfinite(M)) and not np.allclose(M, np.sqrt(50.0))


def test_update_D_off_keeps_metric(stream):
    X, Y = stream
    s, _ = jlwpr.fit(jlwpr.init(2, 1, capacity_limit=96, update_D=False, **CONFIGS["B"]), X, Y)
    act = np.asarray(s.rfs.active[0])
    np.testing.assert_array_equal(np.asarray(s.rfs.D[0])[act], 50.0)


def test_bisquare_kernel_learns(stream):
    X, Y = stream
    s = jlwpr.init(2, 1, capacity_limit=128, kernel="bisquare", init_D=20.0, init_alpha=100.0, w_gen=0.2)
    s, _ = jlwpr.fit(s, X, Y)
    G, YT = cross_grid()
    assert nmse(YT, np.asarray(jlwpr.predict(s, G).mean)[:, 0]) < 0.15


@pytest.mark.parametrize("rule", ["narrower", "wider"])
def test_pruning(rule):
    rng = np.random.default_rng(4)
    X = rng.uniform(-1, 1, (3000, 2))
    s = jlwpr.init(2, 1, capacity_limit=128, w_gen=0.2, w_prune=0.6, init_D=50.0, prune=rule)
    s, _ = jlwpr.fit(s, X, cross(X))
    assert int(s.n_pruned[0]) > 0 and int(jlwpr.num_rfs(s)[0]) > 0
    # two RFs at the same centre: the rule decides which one goes
    t = jlwpr.init(1, 1, capacity_limit=4, w_prune=0.5, init_D=4.0, prune=rule)
    t = jlwpr.model.add_rf(t, jnp.zeros(1), 0.0)
    t = jlwpr.model.add_rf(t, jnp.zeros(1), 0.0)
    t = t.with_rfs(t.rfs._replace(D=t.rfs.D.at[0, 1].set(9.0), M=t.rfs.M.at[0, 1].set(3.0)))
    t, _ = jlwpr.update(t, jnp.zeros(1), jnp.zeros(1))
    kept = np.asarray(t.rfs.D[0, :2, 0])[np.asarray(t.rfs.active[0, :2])]
    assert int(t.n_pruned[0]) == 1 and kept.size == 1
    assert kept[0] == (4.0 if rule == "narrower" else 9.0)


def test_long_run_short_variant():
    """A smooth 2-D stream of 50 000 updates: no NaN, bounded RF count, no refusals."""
    _long_run(50_000)


@pytest.mark.slow
def test_long_run_million_updates():
    """10⁶ updates on a smooth stream (no NaN, a bounded RF count)."""
    _long_run(1_000_000)


def _long_run(T: int):
    t = np.arange(T) * 0.01
    X = np.stack([np.sin(0.31 * t) + 0.3 * np.sin(1.7 * t), np.cos(0.23 * t) * np.sin(0.05 * t)], 1)
    Y = cross(X) + 0.05 * np.sin(13.0 * t)
    s = jlwpr.init(2, 1, capacity_limit=256, active_limit=32, **CONFIGS["B"])
    counts = []  # the RF count after each tenth of the stream
    step = T // 10
    for k in range(0, T, step):
        s, yp = jlwpr.fit(s, X[k : k + step], Y[k : k + step])
        assert np.all(np.isfinite(np.asarray(yp)))
        counts.append(int(jlwpr.num_rfs(s)[0]))
    leaves = jax.tree_util.tree_leaves(s.rfs)
    assert all(
        np.all(np.isfinite(np.asarray(a))) for a in leaves if jnp.issubdtype(a.dtype, jnp.floating)
    )
    assert int(s.n_refused[0]) == 0 and counts[-1] < 200
    assert counts[-1] <= counts[len(counts) // 2] + 10, counts  # the count saturates
    G = X[-2000:]
    assert nmse(cross(G), np.asarray(jlwpr.predict(s, G).mean)[:, 0]) < 0.05


@pytest.mark.parametrize("active_size", [4, 32])
def test_sparse_prediction_equals_dense(stream, active_size):
    """The active-set prediction (with its fallback to all RFs) equals visiting all RFs."""
    X, Y = stream
    s = jlwpr.init(2, 1, capacity_limit=96, active_limit=active_size, **CONFIGS["B"])
    s, _ = jlwpr.fit(s, X, Y)
    G, _ = cross_grid()
    for cut in (0.0, 0.001, 0.1):
        p, c, _ = jlwpr.predict(s, G, cutoff=cut, conf=True)
        pd, cd, _ = jlwpr.predict(s, G, cutoff=cut, conf=True, dense=True)
        np.testing.assert_allclose(np.asarray(p), np.asarray(pd), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(np.asarray(c), np.asarray(cd), rtol=1e-9, atol=1e-12)


def test_the_public_namespace_is_small_and_the_machinery_in_submodules():
    """Fifteen names at the top (issue 36: was 33) and four submodules for the machinery; every
    name a submodule lists exists there, and no machinery name leaks back to the top."""
    api = {"lwpr", "with_prior", "Learner", "init", "update", "fit", "predict",
           "predict_jacobian", "Prediction", "LWPRState", "LWPRParams", "make_params",
           "num_rfs", "save", "load"}
    subs = {"growth", "parallel", "metric_rules", "model"}
    assert set(jlwpr.__all__) == api | subs
    for name in subs:
        mod = getattr(jlwpr, name)
        assert mod.__all__ and all(hasattr(mod, k) for k in mod.__all__)
        assert not set(mod.__all__) & set(dir(jlwpr)), name
