"""The learning sample's acceleration (`Settings.sample`, `LoopConfig.sample`, ``--sample``;
docs/experiment.md §5): ``desired`` trains at exactly the prediction's query, ``observed`` is
the loop of before the setting, bit for bit."""

import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import dynamics
import jlwpr
from sweeps import grid, paper
from sweeps.closed_loop import DT_CONTROL, LoopConfig, LoopParams, Reference, make_closed_loop
from sweeps.control import default_gains, learner_input
from sweeps.settings import SAMPLES, InputError, Settings, init_lwpr, normalisation

N = 24  #: control steps of the short loops


def _short_loop(robot, cfg: LoopConfig):
    """``N`` control steps of a fast sinusoid around the asterisk's start (no IK: quick), the
    learner without prior in 64 slots, native plant: (final state, log, reference)."""
    model = dynamics.perturb(robot, scale=1.1)
    q0 = jnp.array([0.0, 0.583, -3.351, 0.0, 1.197, 0.0])
    t = jnp.arange(N) * DT_CONTROL
    w, a = 2 * jnp.pi * 2.0, 0.2
    s, c = jnp.sin(w * t)[:, None], jnp.cos(w * t)[:, None]
    ref = Reference(q0 + a * s, a * w * c * jnp.ones(6), -a * w**2 * s * jnp.ones(6))
    norm_in, norm_out = normalisation(ref, np.full(6, 50.0))
    loop = make_closed_loop(robot, cfg)
    lw = init_lwpr(Settings(capacity=64), norm_in, norm_out)
    st, log = loop.run(model, LoopParams(default_gains(model, q0)),
                       loop.init(q0, jnp.zeros(6), lw), ref)
    return st, log, ref


def _cfg(**kw) -> LoopConfig:
    return LoopConfig(controller="lwpr", prior="none", plant="native", **kw)


#: Today's loop before the setting existed (commit f68e445, `_short_loop(robot, _cfg())`,
#: float64): the last applied torque and the final joint positions, as float.hex.
BEFORE_U = ["0x1.a3a7c9e31b106p+5", "0x1.199e7e9ce5524p+6", "0x1.1faafe05ae03dp+4",
            "0x1.4afacc2bbeea4p+1", "0x1.28f28c0e03594p+1", "0x1.2657ced6c0eb9p+1"]
BEFORE_Q = ["0x1.fc76d4593cc54p-6", "0x1.36dcf63682066p-1", "-0x1.ab08f1e35fa36p+1",
            "0x1.1040acde75d5cp-5", "0x1.3ad8ce5d8fe2ep+0", "0x1.33afaaa23a264p-5"]


def test_observed_sample_is_the_loop_of_before(robot):
    """The default reading is ``observed``, and its loop is today's loop of before the setting,
    bit for bit (the reference values were recorded from that code)."""
    assert LoopConfig().sample == "observed" and Settings().sample == "observed"
    st, log, _ = _short_loop(robot, _cfg())
    st2, log2, _ = _short_loop(robot, _cfg(sample="observed"))
    for a, b in zip(jax.tree_util.tree_leaves((st, log)), jax.tree_util.tree_leaves((st2, log2)),
                    strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert [float(v).hex() for v in np.asarray(log.u[-1])] == BEFORE_U
    assert [float(v).hex() for v in np.asarray(st.plant.q)] == BEFORE_Q


def _spy(monkeypatch) -> dict:
    """Record the input of every `predict` and `update` of the closed loop's learner (the
    learner `jlwpr.with_prior` returns), in order, through ordered debug callbacks."""
    seen = {"predict": [], "update": []}
    real = jlwpr.with_prior

    def record(kind):
        return lambda v: seen[kind].append(np.array(v))

    def with_prior(*a, **k):
        learner = real(*a, **k)

        def predict(state, x, **kw):
            jax.debug.callback(record("predict"), x, ordered=True)
            return learner.predict(state, x, **kw)

        def update(state, x, y, **kw):
            jax.debug.callback(record("update"), x, ordered=True)
            return learner.update(state, x, y, **kw)

        return types.SimpleNamespace(init=learner.init, fit=learner.fit, predict=predict,
                                     update=update)

    monkeypatch.setattr(jlwpr, "with_prior", with_prior)
    return seen


@pytest.mark.parametrize("sample", SAMPLES)
def test_each_reading_trains_at_its_sample(robot, monkeypatch, sample):
    """``desired``: every update's input is the same step's prediction input, bit for bit;
    ``observed``: it is (q, qd, qdd_obs) as the loop logs it, which differs from the query
    (the robot lags the fast sinusoid)."""
    seen = _spy(monkeypatch)
    _, log, ref = _short_loop(robot, _cfg(sample=sample))
    x_pred, x_upd = np.stack(seen["predict"]), np.stack(seen["update"])
    assert x_pred.shape == x_upd.shape == (N, 18)
    query = np.asarray(jax.vmap(learner_input)(log.q, log.qd, ref.qdd))
    np.testing.assert_array_equal(x_pred, query)
    if sample == "desired":
        np.testing.assert_array_equal(x_upd, x_pred)
    else:
        np.testing.assert_array_equal(
            x_upd, np.asarray(jax.vmap(learner_input)(log.q, log.qd, log.qdd)))
        assert np.abs(x_upd[:, 12:] - x_pred[:, 12:]).max() > 1.0  # rad/s^2: they differ


def test_sample_is_validated():
    with pytest.raises(InputError, match="sample must be one of"):
        Settings(sample="obs")
    with pytest.raises(InputError, match="sample must be one of"):
        Settings.from_dict({"sample": 1})
    with pytest.raises(ValueError, match="sample must be one of"):
        LoopConfig(sample="measured")
    s = Settings.from_dict({"sample": "desired"})
    assert s.sample == "desired" and Settings.from_dict(s.to_dict()) == s
    cfgs = paper.loop_configs(["full", "gravity-residual"], "brax", "desired")
    assert {c.sample for c in cfgs} == {"desired"}
    assert [c.name for c in cfgs] == [c.name for c in paper.loop_configs(
        ["full", "gravity-residual"], "brax")] == ["ct", "lwpr-full", "lwpr-gravity-residual"]


@pytest.mark.parametrize("command", ["paper", "grid"])
def test_commands_refuse_a_bad_sample(tmp_path, capsys, command):
    main = paper.main if command == "paper" else grid.main
    with pytest.raises(SystemExit) as exit_:
        main(["--sample", "measured", "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert exit_.value.code == 2
    assert "argument --sample: invalid choice: 'measured'" in err and "desired" in err, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("command", ["paper", "grid"])
def test_commands_read_the_sample_over_the_config_file(tmp_path, command):
    """``--sample`` overrides the ``--config`` file's, as ``--friction`` does; a bad one in
    the file is refused in plain words (`sweeps.cli.settings`)."""
    from sweeps import cli

    parse = paper.parse_args if command == "paper" else grid.parse_args
    f = tmp_path / "s.json"
    f.write_text('{"sample": "desired"}')
    assert cli.settings(parse(["--config", str(f)])).sample == "desired"
    assert cli.settings(parse(["--config", str(f), "--sample", "observed"])).sample == "observed"
    assert cli.settings(parse([])).sample == "observed"
    f.write_text('{"sample": "measured"}')
    with pytest.raises(InputError, match="sample must be one of"):
        cli.settings(parse(["--config", str(f)]))


@pytest.mark.parametrize("sample", SAMPLES)
def test_every_table_and_the_summary_name_the_reading(tmp_path, sample):
    import json

    from sweeps import protocol as proto
    from sweeps.settings import SAMPLE_CAPTIONS

    protocols = proto.PROTOCOLS["smoke"]
    rms = {"ct": {"slow": np.ones((1, 6)), "fast": np.ones((1, 6))},
           "lwpr-full": {"slow": np.ones((2, 6)), "fast": np.ones((2, 6))}}
    summary = {"sample": sample}
    mds = paper.write_outputs(str(tmp_path), protocols, {p.name: rms for p in protocols},
                              summary)
    caption = SAMPLE_CAPTIONS[sample]
    for p, md in zip(protocols, mds, strict=True):
        assert caption in md.splitlines()[0]
        rows = json.loads((tmp_path / f"{p.name}.json").read_text())
        assert rows and all(caption in r["caption"] for r in rows)
        csv = (tmp_path / f"{p.name}.csv").read_text().splitlines()
        assert csv[0].startswith("caption,") and all(caption in line for line in csv[1:])
    assert json.loads((tmp_path / "summary.json").read_text())["sample"] == sample
    assert set(summary["shape_counts"]) == {"holds", "fails", "better", "n/a"}
