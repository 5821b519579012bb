"""Sizes that follow the live model: a run that grows equals a run allocated at its limits;
the update's search by a box index equals the pass over all slots."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jlwpr
from jlwpr._src.update import fit_chunk
from tests.jlwpr.datasets import CONFIGS, cross_data

SIZES = ("capacity", "max_reg", "active_size")


def _same_sizes(a, b):
    sizes = {k: max(getattr(a.config, k), getattr(b.config, k)) for k in SIZES}
    return jlwpr.growth.resize(a, **sizes), jlwpr.growth.resize(b, **sizes)


def _assert_states_equal(a, b, tol=1e-12):
    """Every leaf of the models equal (not of their search caches, which are derived)."""
    a, b = (s._replace(search=None) for s in _same_sizes(a, b))
    for la, lb in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(la), np.asarray(lb), rtol=tol, atol=tol)


@pytest.fixture(scope="module")
def stream4():
    """A 4-D stream on which some RFs need a third PLS direction."""
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (6000, 4))
    Y = np.sin(2 * X[:, 0]) + X[:, 1] * X[:, 2] + 0.5 * X[:, 3] + rng.normal(0, 0.01, 6000)
    return X, Y


def test_growing_run_equals_run_at_limits(stream4):
    """Capacity, active set and PLS depth all grow, and every leaf and prediction equals the run
    that started at the limits (float64, 1e-12)."""
    X, Y = stream4
    s0 = jlwpr.init(4, 1, capacity_limit=256, init_D=2.0, w_gen=0.2)
    assert (s0.config.capacity, s0.config.max_reg, s0.config.active_size) == (64, 2, 8)
    grown, yp = jlwpr.fit(s0, X, Y, chunk=1000)
    big, yp_big = jlwpr.fit(jlwpr.growth.at_limits(s0), X, Y, chunk=1000)
    cfg = grown.config
    assert big.config.capacity == 256 and big.config.max_reg == 4
    assert cfg.capacity > 64 and cfg.max_reg > 2 and cfg.active_size > 8  # it did grow
    n_reg = np.asarray(grown.rfs.n_reg)[np.asarray(grown.rfs.active)]
    assert n_reg.max() == 3  # a direction that needed the larger arrays
    np.testing.assert_allclose(np.asarray(yp), np.asarray(yp_big), rtol=1e-12, atol=1e-12)
    _assert_states_equal(grown, big)
    for s in (grown, big):
        assert int(s.n_refused.sum() + s.n_saturated.sum() + s.n_capped.sum()) == 0


def test_hard_limits_are_counted_as_at_limits(stream4):
    """At a ceiling the model refuses, saturates or withholds, counts it, and still equals the
    run allocated at the ceilings."""
    X, Y = stream4
    s0 = jlwpr.init(4, 1, capacity_limit=24, reg_limit=2, active_limit=4, init_D=2.0, w_gen=0.2)
    grown, yp = jlwpr.fit(s0, X, Y, chunk=1000)
    big, yp_big = jlwpr.fit(jlwpr.growth.at_limits(s0), X, Y, chunk=1000)
    assert grown.config.capacity == 24 and int(jlwpr.num_rfs(grown)[0]) == 24
    assert int(grown.n_refused[0]) > 0 and int(grown.n_saturated[0]) > 0
    np.testing.assert_array_equal(grown.n_refused, big.n_refused)
    np.testing.assert_array_equal(grown.n_saturated, big.n_saturated)
    np.testing.assert_array_equal(grown.n_capped, big.n_capped)
    np.testing.assert_allclose(np.asarray(yp), np.asarray(yp_big), rtol=1e-12, atol=1e-12)
    _assert_states_equal(grown, big)


def test_withheld_directions_are_counted(stream4):
    """With max_reg = 2 the RFs that need a third direction are counted in n_capped."""
    X, Y = stream4
    s, _ = jlwpr.fit(jlwpr.init(4, 1, reg_limit=2, init_D=2.0, w_gen=0.2), X, Y)
    assert s.config.max_reg == 2
    assert int(s.n_capped[0]) > 0


def test_traced_fit_runs_at_its_limits_or_refuses():
    """Inside jit a model cannot grow: it runs at its limits, which gives the eager model;
    with no capacity limit it is refused while tracing (it would stay at its allocation and
    refuse RFs). It updates the whole active set at once, and the model it returns keeps its
    blocks for the eager updates after it."""
    X, Y = cross_data("B", 1)
    X, Y = X[:1500], Y[:1500]
    s0 = jlwpr.init(2, 1, capacity_limit=96, **CONFIGS["B"])
    traced, _ = jax.jit(jlwpr.fit)(s0, X, Y)
    assert traced.config.capacity == 96
    assert traced.config.active_block == s0.config.active_block == 8
    _assert_states_equal(traced, jlwpr.fit(s0, X, Y)[0])
    unlimited = jlwpr.init(2, 1, **{**CONFIGS["B"], "init_D": 400.0})
    with pytest.raises(ValueError, match="no capacity ceiling"):
        jax.jit(jlwpr.fit)(unlimited, X, Y)
    grown, _ = jlwpr.fit(unlimited, X, Y)
    assert grown.config.capacity > 64 and int(grown.n_refused[0]) == 0


def at_its_sizes(s, X, Y):
    """One compiled chunk at the model's capacity (its PLS depth and active set at their
    ceilings), counting the refused RFs: the chunk that `run_growing` reruns with room."""
    Y = jnp.asarray(Y).reshape(len(X), -1)
    return fit_chunk(jlwpr.growth.at_limits(s), jnp.asarray(X), Y, jnp.ones(len(X), bool))


def test_a_burst_of_rfs_grows_in_one_rerun():
    """A chunk that overflows its capacity many times over is rerun once, at a capacity with
    room for the RFs it needed (not once per doubling), and equals the run allocated large."""
    from jlwpr._src.grow import run_growing

    X, Y = cross_data("B", 1)
    X, Y = X[:1500], Y[:1500]
    s0 = jlwpr.init(2, 1, **{**CONFIGS["B"], "init_D": 400.0})  # no capacity limit
    fit = at_its_sizes
    tried = []

    def chunk(s):
        tried.append(s.config.capacity)
        return fit(s, X, Y)

    grown, _ = run_growing(chunk, s0)
    big, _ = fit(jlwpr.growth.resize(s0, capacity=4096), X, Y)
    n = int(jlwpr.num_rfs(big)[0])
    assert n > 4 * 64 and int(big.n_refused[0]) == 0  # the burst: several doublings' worth
    assert len(tried) == 2 and tried[0] == 64 and n <= tried[1]
    assert int(grown.n_refused[0]) == 0
    _assert_states_equal(grown, big)


def test_capacity_grows_after_a_chunk_for_the_next_one():
    """After a chunk that fitted, the capacity doubles exactly while the live RFs plus the
    chunk's gain would not fit: a model still creating RFs gets room before the next chunk
    needs it, and one that has slowed down keeps its size, fuller than 3/4 included."""
    from jlwpr._src.grow import run_growing

    X, Y = cross_data("B", 1)
    fit = at_its_sizes
    kept_full = grew = 0
    for init_D, n in ((100.0, 250), (50.0, 100)):  # a burst that grows; a store that fills up
        s = jlwpr.init(2, 1, **{**CONFIGS["B"], "init_D": init_D})
        for k in range(0, 3000, n):
            before = int(jlwpr.num_rfs(s)[0])
            tried = []

            def chunk(st, k=k, n=n, tried=tried):
                tried.append(st.config.capacity)
                return fit(st, X[k : k + n], Y[k : k + n])

            s, _ = run_growing(chunk, s)
            after, K = int(jlwpr.num_rfs(s)[0]), s.config.capacity
            need, expected = after + max(after - before, 0), tried[-1]
            while need > expected:
                expected *= 2
            assert K == expected and int(s.n_refused[0]) == 0
            grew += K > tried[-1]
            kept_full += K == tried[-1] and after > 0.75 * K
    assert grew >= 1 and kept_full >= 1


def test_resize_keeps_predictions_and_refuses_shrinking():
    X, Y = cross_data("B", 2)
    X, Y = X[:2000], Y[:2000]
    s, _ = jlwpr.fit(jlwpr.init(2, 1, **CONFIGS["B"]), X, Y)
    r = jlwpr.growth.resize(s, capacity=2 * s.config.capacity, max_reg=2, active_size=32)
    G = jnp.asarray(X[:50])
    np.testing.assert_allclose(
        np.asarray(jlwpr.predict(r, G, conf=True).conf),
        np.asarray(jlwpr.predict(s, G, conf=True).conf),
        rtol=1e-12,
    )
    np.testing.assert_array_equal(jlwpr.num_rfs(r), jlwpr.num_rfs(s))
    with pytest.raises(ValueError, match="grow"):
        jlwpr.growth.resize(s, capacity=s.config.capacity // 2)
    limited = jlwpr.init(2, 1, capacity_limit=100)
    with pytest.raises(ValueError, match="up to 100"):
        jlwpr.growth.resize(limited, capacity=128)
    for bad in (1, -2, 2.0, True):
        with pytest.raises(ValueError, match="active_block"):
            jlwpr.growth.resize(s, active_block=bad)
    with pytest.raises(ValueError, match="active_block"):
        jlwpr.init(2, 1, active_block=1)


def _without_search(state):
    return jlwpr.growth.resize(state, search_size=0)


@pytest.mark.parametrize("case", ["cross", "puma"])
def test_candidate_search_equals_the_pass_over_all_slots(case, stream4):
    """The update's active set found among the box index's candidates gives the model of the
    pass over all slots: same RFs, leaves and predictions (float64), with more RFs than
    candidates, so that the steps that did not read all slots left RFs out."""
    if case == "cross":
        X, Y = cross_data("B", 3)
        X, Y = X[:3000], Y[:3000]
        order = np.argsort(np.arctan2(X[:, 1], X[:, 0]))  # a path around the origin
        X, Y = X[order], Y[order]
        s0 = jlwpr.init(2, 1, **{**CONFIGS["B"], "init_D": 200.0})
    else:
        import dynamics

        X, Y = dynamics.sum_of_sines_stream(dynamics.puma560(), 2500, seed=1)
        X, Y = X, Y[:, :2]
        s0 = jlwpr.init(18, 2, init_D=25.0, w_gen=0.2, init_alpha=50.0, norm_in=X.std(0),
                        norm_out=Y.std(0))
    s0 = jlwpr.growth.resize(s0, capacity=256)  # more slots than candidates: the search is used
    assert s0.config.uses_search
    a, ya = jlwpr.fit(s0, X, Y, chunk=500)
    b, yb = jlwpr.fit(_without_search(s0), X, Y, chunk=500)
    assert a.config.uses_search and int(a.search.n_full) < len(X) // 2
    assert np.min(jlwpr.num_rfs(a)) > a.config.search_size
    np.testing.assert_array_equal(jlwpr.num_rfs(a), jlwpr.num_rfs(b))
    np.testing.assert_allclose(np.asarray(ya), np.asarray(yb), rtol=1e-12, atol=1e-12)
    _assert_states_equal(a, b)


def test_prior_learner_search_equals_the_pass_over_all_slots():
    """The paper's learner (Taylor RFs from a prior, a cached linear model per RF): its
    creation checks and updates found among the candidates, and its predictions at the
    reference's cutoff 0.001 summed over them, equal the passes over all slots (float64)."""
    import dynamics

    robot = dynamics.puma560()
    X, Y = dynamics.sum_of_sines_stream(robot, 1500, seed=2)
    prior = dynamics.make_prior(dynamics.perturb(robot, scale=1.1), "full")
    base = jlwpr.lwpr(18, 6, init_D=25.0, w_gen=0.2, kappa=10.0, norm_in=X.std(0),
                      linear_cache=True)
    learner = jlwpr.with_prior(base, prior)
    s0 = jlwpr.growth.resize(learner.init(), capacity=256)
    a, ya = learner.fit(s0, X, Y, chunk=500)
    b, yb = learner.fit(_without_search(s0), X, Y, chunk=500)
    assert a.config.uses_search and int(a.search.n_full) < len(X) // 2
    assert np.min(jlwpr.num_rfs(a)) > a.config.search_size
    np.testing.assert_array_equal(jlwpr.num_rfs(a), jlwpr.num_rfs(b))
    np.testing.assert_allclose(np.asarray(ya), np.asarray(yb), rtol=1e-12, atol=1e-12)
    _assert_states_equal(a, b)
    trained = int(jlwpr.num_rfs(a).sum())
    for x in X[::100] + 0.5 * X.std(0):  # queries off the data: some create RFs
        a, pa = learner.predict(a, x, cutoff=0.001)
        b, pb = learner.predict(b, x, cutoff=0.001)
        np.testing.assert_allclose(np.asarray(pa.mean), np.asarray(pb.mean), rtol=1e-12,
                                   atol=1e-12)
    assert a.config.uses_search and int(jlwpr.num_rfs(a).sum()) > trained
    _assert_states_equal(a, b)


def _box_test_model(case):
    """A model trained on a smooth stream with its box index in use, and queries on and off
    the stream."""
    if case == "puma":
        import dynamics

        X, Y = dynamics.sum_of_sines_stream(dynamics.puma560(), 3000, seed=4)
        Y = Y[:, :2]
        s0 = jlwpr.init(18, 2, init_D=25.0, w_gen=0.2, init_alpha=50.0, norm_in=X.std(0),
                        norm_out=Y.std(0))
    else:  # the cross function walked around the origin, with full metrics (Gershgorin)
        X, Y = cross_data("A", 5)
        order = np.argsort(np.arctan2(X[:, 1], X[:, 0]))
        X, Y = X[order][:4000], Y[order][:4000]
        s0 = jlwpr.init(2, 1, **{**CONFIGS["A"], "init_D": 800.0})
    s0 = jlwpr.growth.resize(s0, capacity=512, search_size=64)
    a, _ = jlwpr.fit(s0, X, Y, chunk=500)
    rng = np.random.default_rng(0)
    queries = np.concatenate([X[::37], X[::61] + 0.3 * X.std(0) * rng.standard_normal(X[::61].shape)])
    return a, queries


@pytest.mark.parametrize("case", ["puma", "cross-full-metric"])
def test_box_index_bounds_every_distance(case):
    """The search's box index against the distances of all slots (numpy): at queries on and
    off a trained stream each block's bound is at most the least distance of its live RFs, so
    every RF above the threshold is among the candidates whenever they are exact, with the
    distances of the pass over all slots; the boxes the updates kept up hold the boxes built
    afresh; and the candidates leave live RFs out (the index does prune)."""
    from jlwpr._src import search as search_lib
    from jlwpr._src.state import BLOCK
    from jlwpr._src.store import store_distances

    a, queries = _box_test_model(case)
    cfg, p, kept = a.config, a.params, a.search
    assert cfg.uses_search and bool(kept.valid) and (cfg.diag_only == (case == "puma"))
    fresh = search_lib.build(cfg, a.store, kept)
    assert np.all(kept.lo <= fresh.lo) and np.all(kept.hi >= fresh.hi)
    assert np.all(kept.g <= fresh.g)
    O, K = cfg.n_out, cfg.capacity
    nb = -(-K // BLOCK)
    lo, hi, g = (np.asarray(v) for v in (kept.lo, kept.hi, kept.g))
    qt = float(search_lib.threshold_distance(cfg, p))
    exact = left_out = near_total = 0
    for x in queries:
        xn = np.asarray(x / p.norm_in)
        q = np.asarray(store_distances(cfg, a.store, xn))
        gap = np.maximum(np.maximum(lo - xn, xn - hi), 0.0)
        with np.errstate(invalid="ignore"):
            lb = np.where(np.isinf(lo[..., 0]), np.inf, np.sum(g * gap * gap, axis=-1))
        least = np.pad(q, ((0, 0), (0, nb * BLOCK - K)), constant_values=np.inf)
        least = least.reshape(O, nb, BLOCK).min(-1)
        assert np.all(lb <= least * (1 + 1e-9))
        _, cand = search_lib.candidates(cfg, p, a.store, kept, xn)
        idx, cq = np.asarray(cand.idx), np.asarray(cand.q)
        if not bool(cand.exact):
            continue
        exact += 1
        for o in range(O):
            near = np.flatnonzero(q[o] < qt)
            near_total += near.size
            assert set(near) <= set(idx[o][idx[o] >= 0])
            has = idx[o] >= 0
            np.testing.assert_allclose(cq[o][has], q[o][idx[o][has]], rtol=1e-14)
        left_out += int(np.isfinite(q).sum() - np.isfinite(cq).sum())
    assert exact > 0.8 * len(queries) and near_total > 0 and left_out > 0.5 * exact


def test_search_switches_itself_off_without_locality():
    """On shuffled samples nearly every step finds more blocks near it than the candidates
    hold: the search is switched off, and the result is that of the pass over all slots."""
    X, Y = cross_data("B", 4)
    X, Y = X[:2000], Y[:2000]
    s0 = jlwpr.growth.resize(jlwpr.init(2, 1, **{**CONFIGS["B"], "init_D": 400.0}), capacity=256)
    a, ya = jlwpr.fit(s0, X, Y, chunk=500)
    b, yb = jlwpr.fit(_without_search(s0), X, Y, chunk=500)
    assert not a.config.uses_search
    np.testing.assert_allclose(np.asarray(ya), np.asarray(yb), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("block", [2, 8])
def test_active_set_in_blocks_equals_one_vectorised_update(block):
    """Beyond each output's first block, the RFs a sample activates are updated in blocks of
    ``active_block`` rows, as many blocks as the sample needs: every leaf and prediction equals
    the update of the whole active set at once (``active_block=0``), on the Puma stream with
    three outputs whose samples activate more RFs than the first block holds (float64; 1e-10:
    XLA vectorises the rows of a block and of the whole set differently, and the round-off of
    2,000 updates reaches a few 1e-12)."""
    import dynamics

    X, Y = dynamics.sum_of_sines_stream(dynamics.puma560(), 2000, seed=3)
    Y = Y[:, :3]
    s0 = jlwpr.init(18, 3, init_D=0.25, w_gen=0.2, init_alpha=50.0, norm_in=X.std(0),
                    norm_out=Y.std(0))
    s0 = jlwpr.growth.resize(s0, capacity=256, active_size=32, search_size=0)
    a, ya = jlwpr.fit(jlwpr.growth.resize(s0, active_block=block), X, Y, chunk=500)
    b, yb = jlwpr.fit(jlwpr.growth.resize(s0, active_block=0), X, Y, chunk=500)
    assert (a.config.active_block, b.config.active_block) == (block, 0)
    np.testing.assert_array_equal(jlwpr.num_rfs(a), jlwpr.num_rfs(b))
    np.testing.assert_allclose(np.asarray(ya), np.asarray(yb), rtol=1e-10, atol=1e-10)
    _assert_states_equal(a, b, tol=1e-10)
    # the blocks were needed: an active set of `block` RFs saturates on this stream
    small = jlwpr.fit(jlwpr.init(18, 3, init_D=0.25, w_gen=0.2, init_alpha=50.0,
                                 norm_in=X.std(0), norm_out=Y.std(0), active_limit=block),
                      X, Y, chunk=500)[0]
    assert int(small.n_saturated.sum()) > 0


@pytest.mark.parametrize("case", ["lwpr", "prior"])
def test_passes_over_the_live_prefix_equal_passes_over_all_slots(case):
    """The passes over all slots read only the leading slots that hold every live RF
    (``live_prefix``, a switch over `store.prefix_sizes`): the model, its a-posteriori outputs
    and its predictions (one query and a batch, with and without confidence bounds) equal those
    of the passes over the whole allocation, while the live RFs fill a middle size of the
    ladder (float64, 1e-12)."""
    import dynamics
    from jlwpr._src.store import live_end, prefix_sizes

    robot = dynamics.puma560()
    X, Y = dynamics.sum_of_sines_stream(robot, 3000, seed=3)
    Y = Y[:, :2]
    hyper = dict(init_D=25.0, w_gen=0.2, init_alpha=50.0, norm_in=X.std(0), norm_out=Y.std(0),
                 linear_cache=True, capacity=2048, capacity_limit=2048)
    if case == "lwpr":
        s0, fit = jlwpr.init(18, 2, **hyper), jlwpr.fit
    else:
        prior = dynamics.make_prior(dynamics.perturb(robot, scale=1.1), "full")
        learner = jlwpr.with_prior(jlwpr.lwpr(18, 2, kappa=10.0, **hyper),
                                   lambda x: prior(x)[:2])
        s0, fit = learner.init(), learner.fit
    s0 = jlwpr.growth.resize(s0, search_size=0)  # every update's distances over the slots
    assert s0.config.live_prefix and prefix_sizes(2048) == (256, 512, 1024, 2048)
    a, ya = fit(s0, X, Y, chunk=500)
    b, yb = fit(jlwpr.growth.resize(s0, live_prefix=False), X, Y, chunk=500)
    assert 512 < int(live_end(a.config, a.store)) <= 1024  # the branches below 2048 ran
    np.testing.assert_array_equal(jlwpr.num_rfs(a), jlwpr.num_rfs(b))
    np.testing.assert_allclose(np.asarray(ya), np.asarray(yb), rtol=1e-12, atol=1e-12)
    _assert_states_equal(a, b)
    queries = X[::50] + 0.2 * X.std(0)
    for conf in (False, True):
        pa, pb = (jlwpr.predict(s, queries, conf=conf) for s in (a, b))
        for la, lb in zip(pa, pb, strict=True):
            if la is not None:
                np.testing.assert_allclose(np.asarray(la), np.asarray(lb), rtol=1e-12, atol=1e-12)
    if case == "prior":  # the creating prediction of the closed loop
        for x in queries[:10]:
            a, pa = learner.predict(a, x)
            b, pb = learner.predict(b, x)
            np.testing.assert_allclose(np.asarray(pa.mean), np.asarray(pb.mean), rtol=1e-12,
                                       atol=1e-12)
        _assert_states_equal(a, b)
