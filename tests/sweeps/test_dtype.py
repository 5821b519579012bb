"""The learner's float dtype (`Settings.dtype`): a float32 learner in the float64 closed loop."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dynamics
import jlwpr
from sweeps import control
from sweeps import trajectory as tr
from sweeps.closed_loop import LoopConfig, LoopParams, Reference, make_closed_loop
from sweeps.settings import Settings, init_lwpr, normalisation
from tests.sweeps import FORMER_LWPR


def test_dtype_is_validated_and_read_from_json(tmp_path):
    with pytest.raises(ValueError, match="dtype must be one of"):
        Settings(dtype="float16")
    with pytest.raises(ValueError, match="dtype must be one of"):
        Settings.from_dict({"dtype": "int32"})
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"dtype": "float32", "lwpr": {"w_gen": 0.2}}))
    s = Settings.from_json(str(f))
    assert s.dtype == "float32" and s.lwpr["w_gen"] == 0.2
    assert Settings.from_dict(s.to_dict()) == s


@pytest.mark.slow  # compile-heavy: two closed loops with the full prior, float32 and float64
def test_float32_learner_tracks_like_float64():
    """200 control steps of the slow asterisk with the full prior: the float32 learner keeps
    float32 leaves through the scan, and its torques and tracking error agree with the float64
    learner's to float32 precision (the float64 run is the oracle). The learner is the former
    default (init_D (2, 50, 0.5), w_gen 0.1) in 64 slots, which creates few RFs in 200 steps,
    so that no creation decision sits at the threshold where the two precisions could part."""
    robot = dynamics.puma560()
    model = dynamics.perturb(robot, scale=1.1)
    traj, _ = tr.joint_trajectory(robot, tr.SPEEDS["slow"], 1.0 / 400.0)
    n = 200
    ref = Reference(traj.q[:n], traj.qd[:n], traj.qdd[:n])
    tau = jax.vmap(lambda a, b, c: dynamics.inverse_dynamics(model, a, b, c))(
        traj.q, traj.qd, traj.qdd)
    norm_in, norm_out = normalisation(traj, np.abs(np.asarray(tau)).max(0))
    loop = make_closed_loop(robot, LoopConfig(controller="lwpr", prior="full", plant="native"))
    params = LoopParams(control.default_gains(model, traj.q[0]))
    runs = {}
    for dt in ("float64", "float32"):
        settings = Settings.from_dict(
            {"capacity": 64, "dtype": dt, "lwpr": FORMER_LWPR})
        lw = init_lwpr(settings, norm_in, norm_out)
        s, log = loop.run(model, params, loop.init(traj.q[0], jnp.zeros(6), lw), ref)
        floats = [a for a in jax.tree_util.tree_leaves(s.lwpr)
                  if jnp.issubdtype(a.dtype, jnp.floating)]
        assert {a.dtype for a in floats} == {jnp.dtype(dt)}
        assert log.u.dtype == jnp.float64 and s.plant.q.dtype == jnp.float64
        runs[dt] = (np.asarray(log.u_ff, np.float64), np.asarray(log.q - ref.q),
                    np.asarray(jlwpr.num_rfs(s.lwpr)))
    (u64, e64, r64), (u32, e32, r32) = runs["float64"], runs["float32"]
    assert np.all(np.isfinite(u32))
    np.testing.assert_array_equal(r32, r64)
    scale = np.abs(u64).max(0)
    np.testing.assert_allclose(u32 / scale, u64 / scale, atol=3e-4)
    rms32, rms64 = np.sqrt(np.mean(e32**2, 0)), np.sqrt(np.mean(e64**2, 0))
    np.testing.assert_allclose(rms32, rms64, rtol=1e-3)
