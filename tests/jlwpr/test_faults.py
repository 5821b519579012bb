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
    s = jlwpr.init(2, 2, capacity=32, active_size=8, init_D=20.0, w_gen=0.2)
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
    ("add_rf value NaN", lambda s: jlwpr.add_rf(s, FAR, jnp.nan), dict(n_rejected=[1, 0])),
    ("add_rf value inf", lambda s: jlwpr.add_rf(s, FAR, jnp.inf, output=1),
     dict(n_rejected=[0, 1])),
    ("add_rf slope NaN", lambda s: jlwpr.add_rf(s, FAR, 1.0, jnp.array([0.0, jnp.nan])),
     dict(n_rejected=[1, 0])),
    ("add_rf slope inf", lambda s: jlwpr.add_rf(s, FAR, 1.0, jnp.array([jnp.inf, 0.0])),
     dict(n_rejected=[1, 0])),
    ("add_rf x NaN", lambda s: jlwpr.add_rf(s, jnp.array([jnp.nan, 0.0]), 1.0),
     dict(n_rejected=[1, 0])),
    ("add_rf x inf", lambda s: jlwpr.add_rf(s, jnp.array([0.0, -jnp.inf]), 1.0, jnp.ones(2)),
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
    s = jlwpr.init(1, 1, capacity=32, active_size=8, meta=True, meta_rate=1e4, init_alpha=1000.0,
                   init_D=1.0, dtype=dtype)
    s, Yp = jlwpr.fit(s, jnp.asarray(X, dtype), jnp.asarray(Y, dtype))
    assert_rfs_finite(s)
    assert np.all(np.isfinite(np.asarray(Yp)))


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_meta_600k_time_ordered_updates_keep_every_rf_finite(dtype):
    """The issue's 6x10^5 time-ordered updates, with the rates of the short test above."""
    X, Y = slow_sine(600_000)
    s = jlwpr.init(1, 1, capacity=32, active_size=8, meta=True, meta_rate=1e4, init_alpha=1000.0,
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
    ("prior predict complex x", lambda _: _prior_x("predict"), "x must be real"),
    ("prior update complex y", lambda _: _prior_x("update"), "y must be real"),
    ("prior fit complex X", lambda _: _prior_x("fit"), "X must be real"),
    ("fit_parallel complex Y", lambda _: jlwpr.fit_parallel(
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


def test_save_appends_npz_and_replaces(tmp_path, trained):
    jlwpr.save(tmp_path / "m", jlwpr.init(2, 2))
    jlwpr.save(tmp_path / "m", trained)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.npz"]
    assert_only(trained, jlwpr.load(tmp_path / "m.npz"))


def _not_a_model(tmp_path, kind):
    p = tmp_path / f"x.{kind}"
    if kind == "txt":
        p.write_text("hello")
    elif kind == "npy":
        np.save(p, np.zeros(3))
    elif kind == "npz":
        np.savez(p, a=np.zeros(3))
    else:
        np.savez(p, __meta__=np.asarray(json.dumps(dict(library="other", format_version=2))))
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
        "try:\n"
        "    jlwpr.load(sys.argv[1])\n"
        "except ValueError as e:\n"
        "    print(e)\n"
    )
    msg = run_python(code, str(path))
    assert "float64" in msg and "x64 mode is off" in msg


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
        "for name, f in (('par', jlwpr.fit_parallel), ('fit', jlwpr.fit)):\n"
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
