"""Bad input and faults: nothing silent, nothing lost (issue 15), as a catalogue.

Each row is a fault and what must happen: a clear error before anything runs, or a counter that
rises while every other leaf of the state stays bit-identical (``assert_only``). Tiny models,
float64 (conftest); the subprocess tests set host devices or x64 in a fresh interpreter.
"""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dynamics
import jlwpr
from jlwpr._src import metric_rules
from tests.subprocess_run import run_python

COUNTERS = ("n_data", "n_skipped", "n_refused", "n_pruned", "n_saturated", "n_rejected")


def leaves_by_path(state):
    return {jax.tree_util.keystr(k): np.asarray(v)
            for k, v in jax.tree_util.tree_leaves_with_path(state)}


def assert_only(before, after, **delta):
    """``after`` equals ``before`` leaf for leaf, except the named counters, which rose by
    ``delta`` (a scalar or a per-output list)."""
    a, b = leaves_by_path(before), leaves_by_path(after)
    assert a.keys() == b.keys()
    for k in a:
        name = k.split(".")[1] if k.startswith(".") else k
        want = a[k] + np.asarray(delta[name]) if name in delta else a[k]
        np.testing.assert_array_equal(b[k], want, err_msg=k)


@pytest.fixture(scope="module")
def trained():
    """A 2-D, 2-output model with RFs around the origin (|x| < 0.5)."""
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.5, 0.5, (200, 2))
    Y = np.stack([np.sin(3 * X[:, 0]), X[:, 1] ** 2], 1)
    s = jlwpr.init(2, 2, capacity_limit=32, active_limit=8, init_D=20.0, w_gen=0.2)
    s, _ = jlwpr.fit(s, jnp.asarray(X), jnp.asarray(Y))
    assert np.all(np.asarray(jlwpr.num_rfs(s)) > 2)
    return s


FAR = jnp.array([3.0, -3.0])  # no RF activates there: a query or sample creates one


def nan_at_far(x):
    bad = jnp.all(x == FAR)
    return jnp.stack([jnp.sin(x[0]), jnp.where(bad, jnp.nan, x[1])])


def inf_at_far(x):
    bad = jnp.all(x == FAR)
    return jnp.stack([jnp.where(bad, jnp.inf, x[0]), jnp.where(bad, -jnp.inf, x[1])])


def kink_at_far(x):  # finite value, infinite slope: d|t|^(1/2)/dt at t = 0
    return jnp.stack([jnp.sqrt(jnp.abs(x[0] - FAR[0])), jnp.sqrt(jnp.abs(x[1] - FAR[1]))])


def taylor(prior):
    return jlwpr.with_prior(jlwpr.lwpr(2, 2), prior)


def taylor_predict(prior):
    return lambda s: taylor(prior).predict(s, FAR)[0]


def taylor_update(prior):
    return lambda s: taylor(prior).update(s, FAR, jnp.zeros(2))[0]


# (fault, action on the trained model, the counters that rise and by how much); everything else
# in the state must stay bit-identical.
COUNTED = [
    ("add_rf value NaN", lambda s: jlwpr.model.add_rf(s, FAR, jnp.nan), dict(n_rejected=[1, 0])),
    ("add_rf value inf", lambda s: jlwpr.model.add_rf(s, FAR, jnp.inf, output=1),
     dict(n_rejected=[0, 1])),
    ("add_rf slope NaN", lambda s: jlwpr.model.add_rf(s, FAR, 1.0, jnp.array([0.0, jnp.nan])),
     dict(n_rejected=[1, 0])),
    ("add_rf slope inf", lambda s: jlwpr.model.add_rf(s, FAR, 1.0, jnp.array([jnp.inf, 0.0])),
     dict(n_rejected=[1, 0])),
    ("add_rf x NaN", lambda s: jlwpr.model.add_rf(s, jnp.array([jnp.nan, 0.0]), 1.0),
     dict(n_rejected=[1, 0])),
    ("add_rf x inf", lambda s: jlwpr.model.add_rf(s, jnp.array([0.0, -jnp.inf]), 1.0, jnp.ones(2)),
     dict(n_rejected=[1, 0])),
    ("taylor predict, prior inf", taylor_predict(inf_at_far), dict(n_rejected=[1, 1])),
    ("taylor predict, Jacobian inf", taylor_predict(kink_at_far), dict(n_rejected=[1, 1])),
    ("taylor update, prior inf", taylor_update(inf_at_far),
     dict(n_rejected=[1, 1], n_data=1)),
    ("fit, y NaN in one output", lambda s: jlwpr.fit(s, FAR[None], jnp.array([[0.0, jnp.nan]]))[0],
     dict(n_skipped=1)),
    ("update, x inf", lambda s: jlwpr.update(s, jnp.array([jnp.inf, 0.0]), jnp.zeros(2))[0],
     dict(n_skipped=1)),
]


@pytest.mark.parametrize("fault,act,delta", COUNTED, ids=[c[0] for c in COUNTED])
def test_counted_faults_change_nothing_else(trained, fault, act, delta):
    after = act(trained)
    assert_only(trained, after, **delta)
    y = jlwpr.predict(after, jnp.array([[0.1, 0.2], [2.0, 2.0]])).mean
    assert np.all(np.isfinite(np.asarray(y))), fault


def test_nan_prior_rejects_only_its_output_and_poisons_nothing(trained):
    """A prior NaN in output 1 only: output 0 gets its Taylor RF, output 1 none; output 1 still
    predicts finite values everywhere (before the fix one NaN RF made it NaN for ever)."""
    learner = taylor(nan_at_far)
    s, y = learner.predict(trained, FAR)
    y = y.mean
    np.testing.assert_array_equal(jlwpr.num_rfs(s) - jlwpr.num_rfs(trained), [1, 0])
    np.testing.assert_array_equal(s.n_rejected, [0, 1])
    np.testing.assert_array_equal(s.n_refused, trained.n_refused)
    assert np.isfinite(float(y[0]))
    q = jnp.asarray(np.random.default_rng(1).uniform(-4, 4, (64, 2)))
    assert np.all(np.isfinite(np.asarray(jlwpr.predict(s, q).mean)))
    for x in q[:8]:
        s, yq = learner.predict(s, x)
        assert np.all(np.isfinite(np.asarray(yq.mean)))


def test_a_batch_of_models_fits_eagerly_as_its_single_runs():
    """The documented sweep: a batch of models over stacked hyperparameters, fitted eagerly,
    grows together and gives each configuration's single run (RF counts, predictions). Under
    jax.vmap one configuration stayed at its 64 starting slots."""
    ps, P = _stacked_params()
    X, Y = _cross(3000)
    S, Yp = jlwpr.fit(jax.vmap(lambda p: jlwpr.init(2, 1, params=p))(P), X, Y)
    q = np.random.default_rng(1).uniform(-1, 1, (200, 2))
    mean = jax.vmap(lambda s: jlwpr.predict(s, q).mean)(S)
    assert S.config.active_block == jlwpr.init(2).config.active_block
    for i, p in enumerate(ps):
        s, yp = jlwpr.fit(jlwpr.init(2, 1, params=p), X, Y)
        np.testing.assert_array_equal(jlwpr.num_rfs(S)[i], jlwpr.num_rfs(s))
        np.testing.assert_array_equal(S.n_refused[i], s.n_refused)
        np.testing.assert_allclose(Yp[i], yp, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(mean[i], jlwpr.predict(s, q).mean, rtol=1e-9, atol=1e-12)
    assert int(jlwpr.num_rfs(S)[2, 0]) > 64  # the one that stayed at 64 under vmap


def test_residual_prior_nan_in_one_output_leaves_the_other_learning():
    """Residual mode with a prior that is NaN in output 0: output 1 learns as with a finite
    prior, output 0 counts each sample in n_rejected, and nothing is counted as bad data
    (before: no RF in either output and n_skipped 200)."""
    X, Y = _cross(200)
    Y2 = np.stack([Y, X[:, 1]], 1)
    nan0 = jlwpr.with_prior(jlwpr.lwpr(2, 2), lambda x: jnp.stack([jnp.nan * x[0], x[1]]),
                            mode="residual")
    ok = jlwpr.with_prior(jlwpr.lwpr(2, 2), lambda x: jnp.stack([0.0 * x[0], x[1]]),
                          mode="residual")
    s, _ = nan0.fit(nan0.init(), X, Y2)
    r, _ = ok.fit(ok.init(), X, Y2)
    np.testing.assert_array_equal(s.n_rejected, [200, 0])
    assert int(s.n_skipped) == 0 and int(s.n_data) == 200
    assert int(jlwpr.num_rfs(s)[0]) == 0 and int(jlwpr.num_rfs(s)[1]) > 0
    np.testing.assert_array_equal(jlwpr.num_rfs(s)[1], jlwpr.num_rfs(r)[1])
    q = jnp.asarray(X[:20])
    np.testing.assert_allclose(jax.vmap(lambda x: nan0.predict(s, x)[1].mean[1])(q),
                               jax.vmap(lambda x: ok.predict(r, x)[1].mean[1])(q), rtol=1e-12)


def _float32_stream():
    X, _ = _cross(600)
    return X.astype(np.float32), np.sin(3 * X[:, 0]).astype(np.float32)


def test_a_target_beyond_the_dtype_is_skipped_and_counted():
    """One finite y = 1e38 in a float32 stream is skipped and counted like a NaN: the model
    equals the one fitted without it (it was taken, and its RFs' statistics overflowed)."""
    X, Y = _float32_stream()
    s0 = jlwpr.init(2, 1, dtype="float32")
    clean, _ = jlwpr.fit(s0, X, Y)
    Xb, Yb = np.insert(X, 300, X[300], 0), np.insert(Y, 300, np.float32(1e38))
    hit, _ = jlwpr.fit(s0, Xb, Yb)
    assert_only(clean, hit, n_skipped=1)


@pytest.fixture
def no_sample_bound(monkeypatch):
    """The learner without its bound on a sample's size (the second line of defence alone);
    JAX's caches are cleared so that programs traced with and without it are not shared."""
    from jlwpr._src import checks as checks_lib

    jax.clear_caches()
    monkeypatch.setattr(checks_lib, "sample_bound", lambda dtype: float("inf"), raising=False)
    yield
    monkeypatch.undo()
    jax.clear_caches()


def test_an_rf_update_that_overflows_is_restored_not_kept(no_sample_bound):
    """Without the bound, y = 1e38 is learnt, and the updates after it overflow: each such
    update is restored and counted in n_rejected, and every live RF stays finite (before, two
    RFs kept infinite statistics for good). The model is not sound for all that (the sample's
    finite effects are absurd): the bound is what keeps it so."""
    X, Y = _float32_stream()
    s, _ = jlwpr.fit(jlwpr.init(2, 1, dtype="float32"), X[:300], Y[:300])
    s, _ = jlwpr.update(s, X[300], np.float32(1e38))
    s, _ = jlwpr.fit(s, X[301:], Y[301:])
    assert int(s.n_rejected[0]) > 0 and int(s.n_skipped) == 0
    live = np.asarray(s.rfs.active[0])
    for leaf in jax.tree_util.tree_leaves(s.rfs):
        a = np.asarray(leaf)[0][live]
        if np.issubdtype(a.dtype, np.floating):
            assert np.all(np.isfinite(a))


# --- IDBD memory terms (meta=True) -----------------------------------------------------------


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_idbd_rule_keeps_h_finite_under_negative_curvature(dtype):
    """Negative curvature makes h grow by (1 + α|C|) per step: 51^400 overflows either dtype.
    An element with g = 0 then met 0 · inf = NaN in b, α and M."""
    tx = metric_rules.scale_by_lwpr_rate(50.0, meta=True, meta_rate=250.0)
    M = jnp.array([1.0, 1.0], dtype)
    st = tx.init(M)._replace(h=jnp.ones(2, dtype))
    g = jnp.array([0.0, 1e-3], dtype)
    curv = jnp.full(2, -1.0, dtype)

    def step(st, _):
        upd, st = tx.update(g, st, M, transient=1.0, curvature=curv)
        return st, upd

    st, upd = jax.lax.scan(step, st, None, length=400)
    for leaf in (*st, upd):
        assert np.all(np.isfinite(np.asarray(leaf)))
    assert np.all(np.abs(np.asarray(st.h)) <= metric_rules.h_bound(dtype))
    assert float(jnp.max(jnp.abs(st.h))) > 1e10  # it did grow, up to the bound


def test_idbd_rule_never_writes_a_non_finite_metric():
    tx = metric_rules.scale_by_lwpr_rate(50.0, meta=True)
    M = jnp.ones(3)
    st = tx.init(M)
    g = jnp.array([jnp.nan, jnp.inf, 1e-3])
    upd, st2 = tx.update(g, st, M, transient=1.0, curvature=jnp.zeros(3))
    np.testing.assert_array_equal(upd[:2], 0.0)
    for leaf in st2:
        assert np.all(np.isfinite(np.asarray(leaf)))


def slow_sine(T, period=2000.0):
    x = np.sin(2 * np.pi * np.arange(T) / period)[:, None]
    return x, np.sin(3 * x)


def assert_rfs_finite(s, min_live=3):
    rfs = s.rfs
    live = np.asarray(rfs.active)
    assert live.sum() >= min_live
    rate = rfs.opt[1]
    for leaf in (rfs.M, rfs.D, rate.alpha, rate.b, rate.h):
        a = np.asarray(leaf)[live]
        assert np.all(np.isfinite(a))
    assert np.all(np.abs(np.asarray(rate.h)[live]) <= metric_rules.h_bound(rate.h.dtype))


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_meta_time_ordered_stream_keeps_every_rf_finite(dtype):
    """A slow time-ordered 1-D stream with fast rates drives |h| past 1e150 (float64) within
    4000 samples; in float32 it overflowed and killed two RFs by sample 6000."""
    X, Y = slow_sine(6000)
    s = jlwpr.init(1, 1, capacity_limit=32, active_limit=8, meta=True, meta_rate=1e4, init_alpha=1000.0,
                   init_D=1.0, dtype=dtype)
    s, Yp = jlwpr.fit(s, jnp.asarray(X, dtype), jnp.asarray(Y, dtype))
    assert_rfs_finite(s)
    assert np.all(np.isfinite(np.asarray(Yp)))


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_meta_600k_time_ordered_updates_keep_every_rf_finite(dtype):
    """The issue's 6x10^5 time-ordered updates, with the rates of the short test above."""
    X, Y = slow_sine(600_000)
    s = jlwpr.init(1, 1, capacity_limit=32, active_limit=8, meta=True, meta_rate=1e4, init_alpha=1000.0,
                   init_D=1.0, dtype=dtype)
    for k in range(0, len(X), 100_000):
        s, _ = jlwpr.fit(s, jnp.asarray(X[k:k + 100_000], dtype),
                         jnp.asarray(Y[k:k + 100_000], dtype))
        assert_rfs_finite(s, min_live=1)
    assert int(s.n_data) == 600_000


# --- arguments rejected before anything runs ---------------------------------------------------


def _save_into_directory(tmp_path):
    (tmp_path / "m").mkdir()
    jlwpr.save(tmp_path / "m", jlwpr.init(1))


def _prior_x(method):
    learner = jlwpr.with_prior(jlwpr.lwpr(2), lambda x: x[:1] * 0.0)
    s = learner.init()
    x, y = jnp.array([1 + 1j, 0.0]), jnp.ones(1)
    if method == "predict":
        return learner.predict(s, x)
    if method == "update":
        return learner.update(s, x.real, y * 1j)
    return learner.fit(s, x[None], y[None])


def _prior(**kw):
    return jlwpr.with_prior(jlwpr.lwpr(2, **kw), lambda x: x[:1])


def _growing():
    """The issue's learner: on the cross data it grows far beyond its 64 starting slots."""
    return jlwpr.lwpr(2, 1, init_D=400.0, w_gen=0.2)


def _cross(n):
    X = np.random.default_rng(0).uniform(-1, 1, (n, 2))
    return X, np.max([np.exp(-10 * X[:, 0] ** 2), np.exp(-50 * X[:, 1] ** 2),
                      1.25 * np.exp(-5 * (X ** 2).sum(1))], 0)


def _stacked_params(values=((0.1, 25.0, 100.0), (0.2, 50.0, 250.0), (0.3, 400.0, 500.0))):
    ps = [jlwpr.make_params(2, 1, w_gen=w, init_D=d, init_alpha=a) for w, d, a in values]
    return ps, jax.tree_util.tree_map(lambda *a: jnp.stack(a), *ps)


REJECTED = [
    ("w_gen string", lambda _: jlwpr.init(2, w_gen="0.1"), "w_gen must be a number"),
    ("init_D string", lambda _: jlwpr.init(2, init_D="25"), "init_D must be a number"),
    ("norm_in strings", lambda _: jlwpr.init(2, norm_in=["1", "2"]), "norm_in must be a real"),
    ("penalty bool", lambda _: jlwpr.init(2, penalty=True), "penalty must be a real"),
    ("meta_rate complex", lambda _: jlwpr.init(2, meta_rate=1j), "meta_rate must be a real"),
    ("dtype float16", lambda _: jlwpr.init(2, dtype=jnp.float16), "float16 is too narrow"),
    ("dtype bfloat16", lambda _: jlwpr.init(2, dtype=jnp.bfloat16), "bfloat16 is too narrow"),
    ("dtype int32", lambda _: jlwpr.init(2, dtype=jnp.int32), "not a float dtype"),
    ("dtype complex64", lambda _: jlwpr.init(2, dtype=jnp.complex64), "real data"),
    ("make_params float16", lambda _: jlwpr.make_params(2, dtype="float16"), "too narrow"),
    ("params of float16", lambda _: jlwpr.init(2, params=jax.tree_util.tree_map(
        lambda a: a.astype(jnp.float16), jlwpr.make_params(2))), "too narrow"),
    ("save into a directory", _save_into_directory, "is a directory"),
    ("params with dtype float16", lambda _: jlwpr.init(2, params=jlwpr.make_params(2),
                                                       dtype="float16"), "too narrow"),
    ("meta a string", lambda _: jlwpr.init(2, meta="no"), "meta must be True or False"),
    ("diag_only a number", lambda _: jlwpr.init(2, diag_only=0), "diag_only must be True"),
    ("capacity_limit 0 by its name", lambda _: jlwpr.init(2, capacity_limit=0),
     "^capacity_limit must be an"),
    ("capacity above its limit", lambda _: jlwpr.init(2, capacity=128, capacity_limit=100),
     "capacity = 128 exceeds its limit 100"),
    ("capacity beyond memory", lambda _: jlwpr.init(2, capacity_limit=10**9), "GB for the store"),
    ("capacity beyond int32", lambda _: jlwpr.init(2, 3, capacity_limit=10**9), "int32"),
    ("predict cutoff NaN", lambda _: jlwpr.predict(jlwpr.init(2), jnp.zeros(2),
                                                   cutoff=float("nan")), "cutoff must be"),
    ("predict cutoff 2", lambda _: jlwpr.predict(jlwpr.init(2), jnp.zeros((3, 2)), cutoff=2),
     r"cutoff must lie in \[0.0, 1.0\)"),
    ("prior predict cutoff 1", lambda _: _prior().predict(_prior().init(), jnp.zeros(2),
                                                          cutoff=1.0), "cutoff must lie in"),
    ("prior fit chunk -1", lambda _: _prior().fit(_prior().init(), jnp.zeros((4, 2)),
                                                  jnp.zeros(4), chunk=-1), "chunk must be"),
    ("prior fit chunk 0", lambda _: _prior().fit(_prior().init(), jnp.zeros((4, 2)),
                                                 jnp.zeros(4), chunk=0), "chunk must be"),
    ("jit fit, no ceiling", lambda _: jax.jit(_growing().fit)(_growing().init(), *_cross(50)),
     "no capacity ceiling"),
    ("jit update, no ceiling", lambda _: jax.jit(_growing().update)(
        _growing().init(), jnp.zeros(2), jnp.zeros(1)), "no capacity ceiling"),
    ("jit update, below ceilings", lambda _: jax.jit(jlwpr.update)(
        jlwpr.init(2, capacity_limit=100), jnp.zeros(2), jnp.zeros(1)), "below its ceilings"),
    ("vmap fit, no ceiling", lambda _: jax.vmap(lambda p: jlwpr.fit(
        jlwpr.init(2, params=p), *_cross(50)))(_stacked_params()[1]), "no capacity ceiling"),
    ("prior jit update, no ceiling", lambda _: jax.jit(_prior().update)(
        _prior().init(), jnp.zeros(2), jnp.zeros(1)), "no capacity ceiling"),
    ("prior jit predict, below ceilings", lambda _: jax.jit(_prior(capacity_limit=100).predict)(
        _prior(capacity_limit=100).init(), jnp.zeros(2)), "below its ceilings"),
    ("prior predict complex x", lambda _: _prior_x("predict"), "x must be real"),
    ("prior update complex y", lambda _: _prior_x("update"), "y must be real"),
    ("prior fit complex X", lambda _: _prior_x("fit"), "X must be real"),
    ("fit_parallel complex Y", lambda _: jlwpr.parallel.fit_parallel(
        jlwpr.init(1, 2), jnp.zeros((3, 1)), jnp.ones((3, 2)) * 1j), "Y must be real"),
    ("perturb list scale", lambda _: dynamics.perturb(dynamics.puma560(), scale=[1.1, 1.2]),
     "scale must be one number"),
    ("perturb string scale", lambda _: dynamics.perturb(dynamics.puma560(), scale="1.1"),
     "scale must be one number"),
]


@pytest.mark.parametrize("fault,act,match", REJECTED, ids=[r[0] for r in REJECTED])
def test_bad_arguments_are_rejected_with_the_reason(tmp_path, fault, act, match):
    with pytest.raises(ValueError, match=match):
        act(tmp_path)
    assert not list(tmp_path.glob("*.npz")), "nothing may be written"


# --- saving and loading ------------------------------------------------------------------------


def test_save_is_atomic(tmp_path, trained, monkeypatch):
    """A save that dies mid-write leaves the previous file intact and no temporary file."""
    path = tmp_path / "model.npz"
    jlwpr.save(path, trained)
    good = path.read_bytes()

    def dies_midway(file, *args, **kwargs):
        f = open(file, "wb") if isinstance(file, str | os.PathLike) else file  # noqa: SIM115
        f.write(b"PK\x03\x04 partial")
        f.flush()
        raise KeyboardInterrupt("killed while saving")

    monkeypatch.setattr(np, "savez", dies_midway)
    with pytest.raises(KeyboardInterrupt):
        jlwpr.save(path, jlwpr.init(2, 2))
    monkeypatch.undo()
    assert path.read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.npz"]
    assert_only(trained, jlwpr.load(path))


def test_atomic_file_keeps_the_previous_text_when_the_writer_dies(tmp_path):
    """The one atomic writer (`jlwpr.save`'s, and ``sweeps``' reports and results): a block
    that raises leaves the previous file and no temporary file; one that ends replaces the
    file, with an ordinary new file's permissions (not a temporary file's 0600)."""
    from jlwpr._src.io import atomic_file

    path = tmp_path / "table.md"
    with atomic_file(path) as f:
        f.write("first\r\nline ü\n")
    with pytest.raises(KeyboardInterrupt), atomic_file(path) as f:
        f.write("partial")
        raise KeyboardInterrupt("killed while writing")
    assert path.read_bytes() == "first\r\nline ü\n".encode()
    assert os.listdir(tmp_path) == ["table.md"]
    umask = os.umask(0)
    os.umask(umask)
    assert path.stat().st_mode & 0o777 == 0o666 & ~umask
    with pytest.raises(ValueError, match="mode"), atomic_file(path, "a"):
        pass


def test_save_writes_the_name_given_and_replaces(tmp_path, trained):
    """``save("m")`` writes ``m`` (it wrote ``m.npz``, which ``load("m")`` then did not find)."""
    jlwpr.save(tmp_path / "m", jlwpr.init(2, 2))
    jlwpr.save(tmp_path / "m", trained)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]
    assert_only(trained, jlwpr.load(tmp_path / "m"))


def test_save_into_a_missing_folder_names_the_folder(tmp_path, trained):
    with pytest.raises(FileNotFoundError) as err:
        jlwpr.save(tmp_path / "nowhere" / "m.npz", trained)
    assert str(tmp_path / "nowhere") in str(err.value) and ".jlwpr-" not in str(err.value)
    assert not (tmp_path / "nowhere").exists()


def _damaged(tmp_path, trained, how):
    """A saved model damaged: truncated, a leaf removed, or a hyperparameter edited."""
    path = tmp_path / "m.npz"
    jlwpr.save(path, trained)
    if how == "truncated":
        raw = path.read_bytes()
        path.write_bytes(raw[: len(raw) // 2])
        return path
    with np.load(path) as f:
        z = dict(f)
    meta = json.loads(str(z["__meta__"]))
    owner = [name for name, n in meta["fields"] for _ in range(n)]
    if how == "leaf removed":
        del z["leaf_0003"]
    else:
        name, value = how.split(" = ")
        i = owner.index("params") + jlwpr.LWPRParams._fields.index(name)
        z[f"leaf_{i:04d}"] = np.asarray(float(value), z[f"leaf_{i:04d}"].dtype)
    np.savez(path, **z)
    return path


@pytest.mark.parametrize("how,match", [
    ("truncated", "damaged or truncated"), ("leaf removed", "damaged or truncated"),
    ("w_gen = nan", "w_gen must be finite"), ("w_gen = -5", r"w_gen must lie in \(0"),
    ("init_lambda = 2", "init_lambda must lie in")])
def test_load_refuses_a_damaged_or_edited_file_with_a_value_error(tmp_path, trained, how, match):
    """Truncated or edited files raised zipfile.BadZipFile or KeyError, and edited
    hyperparameters loaded unchecked (a NaN w_gen then creates no RF, -5 one per sample)."""
    with pytest.raises(ValueError, match=match):
        jlwpr.load(_damaged(tmp_path, trained, how))


def _not_a_model(tmp_path, kind):
    p = tmp_path / f"x.{kind}"
    if kind == "txt":
        p.write_text("hello")
    elif kind == "npy":
        np.save(p, np.zeros(3))
    elif kind == "npz":
        np.savez(p, a=np.zeros(3))
    else:
        with open(p, "wb") as f:  # a file object: numpy appends no .npz
            np.savez(f, __meta__=np.asarray(json.dumps(dict(library="other", format_version=2))))
    return p


@pytest.mark.parametrize("kind", ["txt", "npy", "npz", "other"])
def test_load_refuses_files_of_another_format(tmp_path, kind):
    with pytest.raises(ValueError, match="not a jlwpr model file"):
        jlwpr.load(_not_a_model(tmp_path, kind))


def test_load_rebuilds_a_search_index_of_the_former_design(tmp_path, trained):
    """A file whose search cache has the former design's leaves (candidate slots, reference
    point and radius before the box index) loads with an empty index, built at its first use;
    every other leaf bit-identical."""
    path = tmp_path / "model.npz"
    jlwpr.save(path, trained)
    with np.load(path) as f:
        meta = json.loads(str(f["__meta__"]))
        arrays = [f[f"leaf_{i:04d}"] for i in range(meta["n_leaves"])]
    at = [n for n, k in meta["fields"] for _ in range(k)].index("search")
    O, N = trained.config.n_out, trained.config.n_in
    arrays[at : at + 3] = [np.full((O, 32), -1, np.int32), np.zeros(N), np.zeros(())]
    np.savez(path, __meta__=np.asarray(json.dumps(meta)),
             **{f"leaf_{i:04d}": a for i, a in enumerate(arrays)})
    r = jlwpr.load(path)
    assert not bool(r.search.valid) and r.search.lo.shape == trained.search.lo.shape
    assert_only(trained._replace(search=None), r._replace(search=None))


@pytest.mark.parametrize("version", [2, 3])
def test_load_reads_files_that_predate_a_counter(tmp_path, trained, version):
    """A file without the newest counter (format 2: by position; format 3: by name) loads with
    that counter at zero and every other leaf bit-identical."""
    newest = [k for k in trained._fields if k.startswith("n_")][-1]
    s = trained._replace(**{newest: getattr(trained, newest) + 1})
    path = tmp_path / "model.npz"
    jlwpr.save(path, s)
    with np.load(path) as f:
        meta = json.loads(str(f["__meta__"]))
        arrays = [f[f"leaf_{i:04d}"] for i in range(meta["n_leaves"])]
    names = [n for n, k in meta["fields"] for _ in range(k)]
    # format 2 had no n_capped, n_rejected, search (trailing fields, read by position); formats
    # 2 and 3 had no kappa and metric_rate (the last two leaves of params)
    gone = ("n_capped", "n_rejected", "search") if version == 2 else (newest,)
    first = names.index("params") + len(jlwpr.LWPRParams._fields)
    new_params = {first - 2, first - 1}
    old = [a for i, (a, n) in enumerate(zip(arrays, names, strict=True))
           if n not in gone and i not in new_params]
    meta = dict(meta, format_version=version, n_leaves=len(old))
    meta["fields"] = [[f[0], f[1] - 2 * (f[0] == "params")] for f in meta["fields"]
                      if f[0] not in gone]
    if version == 2:
        del meta["fields"]
    v = tmp_path / "old.npz"
    np.savez(v, __meta__=np.asarray(json.dumps(meta)),
             **{f"leaf_{i:04d}": a for i, a in enumerate(old)})
    r = jlwpr.load(v)
    assert not np.any(np.asarray(getattr(r, newest)))
    if version == 2:  # the search cache starts empty; the other new counters at zero
        assert not bool(r.search.valid)
        r = r._replace(search=s.search)
        s = s._replace(n_capped=np.zeros_like(s.n_capped))
    assert_only(r, s, **{newest: np.asarray(getattr(s, newest))})


@pytest.mark.integration
def test_load_float64_with_x64_off_says_so(tmp_path, trained):
    path = tmp_path / "model.npz"
    jlwpr.save(path, trained)
    code = (
        "import sys, jax, jlwpr\n"
        "assert not jax.config.jax_enable_x64\n"
        "said = []\n"
        "for act in (lambda: jlwpr.load(sys.argv[1]),\n"
        "            lambda: jlwpr.init(2, params=jlwpr.make_params(2), dtype='float64')):\n"
        "    try:\n"
        "        act()\n"
        "        said.append('accepted')\n"
        "    except ValueError as e:\n"
        "        said.append(str(e))\n"
        "print(' | '.join(said))\n"
    )
    msg = run_python(code, str(path))  # its last line
    assert "accepted" not in msg and msg.count("x64 mode") == 2, msg


# --- the outputs split over devices ---------------------------------------------------------


@pytest.mark.integration
def test_fit_parallel_skips_a_non_finite_sample_everywhere_like_fit():
    """A NaN in one output's y (or in x): `fit` skips the sample for every output and counts it
    once; `fit_parallel` on 2 host devices must learn exactly the same."""
    code = (
        "import json\n"
        "from dynamics.runtime import configure; configure()\n"
        "import jax, numpy as np\n"
        "assert jax.device_count() == 2, jax.devices()\n"
        "import jlwpr\n"
        "from tests.jlwpr.test_parallel import model, stream\n"
        "X, Y = stream(n=120)\n"
        "Y = Y.at[5, 3].set(np.nan).at[9, 0].set(np.inf); X = X.at[20, 1].set(np.nan)\n"
        "res = {}\n"
        "for name, f in (('par', jlwpr.parallel.fit_parallel), ('fit', jlwpr.fit)):\n"
        "    s, Yp = f(model(), X, Y)\n"
        "    res[name] = {k: np.asarray(v).tolist() for k, v in\n"
        "                 [('Yp', Yp), ('q', jlwpr.predict(s, X[::7]).mean), ('rfs', jlwpr.num_rfs(s))]\n"
        "                 + [(c, getattr(s, c)) for c in\n"
        "                  s._fields if c.startswith('n_')]}\n"
        "print(json.dumps(res))\n"
    )
    got = json.loads(run_python(code, xla_flags="--xla_force_host_platform_device_count=2"))
    par, whole = got["par"], got["fit"]
    assert whole["n_skipped"] == 3 and whole["n_data"] == 117
    for k in whole:
        np.testing.assert_allclose(par[k], whole[k], rtol=1e-12, atol=1e-12, err_msg=k)
