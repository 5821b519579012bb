"""The closed loop's learner grows between chunks (`sweeps.protocol.run_stage`): a run that
starts small and grows equals a run allocated at its ceiling (float64)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dynamics
import jlwpr
from jlwpr._src import grow
from sweeps import control, settings
from sweeps import protocol as proto
from sweeps import trajectory as tr
from sweeps.closed_loop import LoopConfig, LoopParams, Reference, make_closed_loop


def _fast_loop(steps, cutoff=0.0):
    """The full-prior closed loop on the first ``steps`` of the fast asterisk (native plant):
    (loop, model, params, reference, the settings' normalisation, trajectory start)."""
    robot = dynamics.puma560()
    model = dynamics.perturb(robot, scale=1.1)
    traj, _ = tr.joint_trajectory(robot, tr.SPEEDS["fast"], 1.0 / 400.0)
    ref = Reference(traj.q[:steps], traj.qd[:steps], traj.qdd[:steps])
    norm = settings.normalisation(traj, np.full(6, 50.0))
    loop = make_closed_loop(robot, LoopConfig(controller="lwpr", prior="full", plant="native",
                                              cutoff=cutoff))
    params = LoopParams(control.default_gains(model, traj.q[0]))
    return loop, model, params, ref, norm, traj.q[0]


@pytest.mark.slow
def test_growing_loop_equals_loop_at_its_ceiling(monkeypatch):
    loop, model, params, ref, (norm_in, norm_out), q0 = _fast_loop(300)
    cfg = settings.Settings(capacity=1024)

    def run(start_capacity):
        monkeypatch.setattr(settings, "LOOP_CAPACITY", start_capacity)
        s0 = loop.init(q0, jnp.zeros(6), settings.init_lwpr(cfg, norm_in, norm_out))
        assert s0.lwpr.config.capacity == start_capacity
        return proto.run_stage(loop, model, params, s0, ref, 1, chunk=100, keep=(0,))

    (grown, g), (big, b) = run(64), run(1024)
    rfs = np.asarray(jlwpr.num_rfs(big.lwpr))
    assert rfs.min() > 64 and int(np.sum(big.lwpr.n_refused)) == 0  # it had to grow
    assert 64 < grown.lwpr.config.capacity <= 1024
    np.testing.assert_array_equal(np.asarray(jlwpr.num_rfs(grown.lwpr)), rfs)
    np.testing.assert_allclose(g.q_logs[0], b.q_logs[0], rtol=0, atol=1e-12)
    same = jlwpr.growth.resize(grown.lwpr, capacity=1024)._replace(search=None)
    for x, y in zip(jax.tree_util.tree_leaves(same),
                    jax.tree_util.tree_leaves(big.lwpr._replace(search=None)), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("cutoff", [0.0, 0.001])
def test_loop_with_search_equals_loop_reading_all_slots(cutoff, monkeypatch):
    """The closed loop's learner with the search's box index (the update's active set and the
    creation checks from its candidates, and at cutoff 0.001 the predictions too) against the
    same loop reading every slot: equal RFs, joint logs and leaves (float64, 600 steps of the
    fast asterisk, more RFs than candidates)."""
    loop, model, params, ref, (norm_in, norm_out), q0 = _fast_loop(600, cutoff)
    cfg = settings.Settings(capacity=1024)
    monkeypatch.setattr(settings, "LOOP_CAPACITY", 256)
    monkeypatch.setattr(grow, "search_size_after",  # keep its size
                        lambda cfg, steps, full: cfg.search_size)
    lw = settings.init_lwpr(cfg, norm_in, norm_out)

    def run(search_size):
        s0 = loop.init(q0, jnp.zeros(6), jlwpr.growth.resize(lw, search_size=search_size))
        return proto.run_stage(loop, model, params, s0, ref, 1, chunk=200, keep=(0,))

    (a, la), (b, lb) = run(64), run(0)
    assert a.lwpr.config.uses_search and not b.lwpr.config.uses_search
    rfs = np.asarray(jlwpr.num_rfs(b.lwpr))
    assert rfs.min() > a.lwpr.config.search_size
    # the candidates serve the creation check and the update (and at 0.001 the prediction):
    # where they sufficed, they left RFs out
    uses = (3 if cutoff else 2) * ref.q.shape[0]
    assert int(a.lwpr.search.n_full) < 0.9 * uses
    np.testing.assert_array_equal(np.asarray(jlwpr.num_rfs(a.lwpr)), rfs)
    np.testing.assert_allclose(la.q_logs[0], lb.q_logs[0], rtol=0, atol=1e-12)
    for x, y in zip(jax.tree_util.tree_leaves(a.lwpr._replace(search=None)),
                    jax.tree_util.tree_leaves(b.lwpr._replace(search=None)), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=1e-12, atol=1e-12)
