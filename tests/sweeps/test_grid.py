"""Vmapped, sharded, resumable hyperparameter sweeps (`sweeps.sweep`, `python -m sweeps.grid`)."""

import json
import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

import jlwpr
from dynamics.priors import make_prior
from sweeps import settings as sweep_settings
from sweeps import sweep as sw
from sweeps.closed_loop import LoopConfig, make_closed_loop
from sweeps.experiment import experiment
from sweeps.protocol import run_stage
from sweeps.settings import Settings, init_lwpr
from sweeps.sweep import task as sweep_task
from tests.subprocess_run import ROOT, run_python
from tests.sweeps import FORMER_LWPR

STREAM = sw.Task(kind="stream", stages=("slow",), n_cycles=(("slow", 2), ("fast", 1)), steps=120,
                 plant="native")
#: two ordinary configurations and an absurd init_D (RFs so narrow that the capacity fills at
#: once and new inputs get no prediction)
CFGS = [dict(w_gen=0.2, init_alpha=10.0), dict(w_gen=0.3, init_alpha=100.0), dict(init_D=1e8)]


@pytest.fixture(scope="module")
def exp():
    return experiment(Settings(capacity=16, active_size=4))


def _sweep(exp, task, cfgs, out, **kw):
    """`sw.run_sweep` counting the traces of its pieces' program (one per store size)."""
    traces = []
    make = sweep_task.make_program

    def counting(*a, **k):
        p = make(*a, **k)

        def run(carry, piece):
            traces.append(1)
            return p.run(carry, piece)

        return p._replace(run=run)

    mp = pytest.MonkeyPatch()
    mp.setattr(sweep_task, "make_program", counting)
    try:
        res = sw.run_sweep(exp, task, cfgs, out, progress=False, **kw)
    finally:
        mp.undo()
    return res, len(traces)


@pytest.fixture(scope="module")
def stream_sweep(exp, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("stream"))
    res, n_traces = _sweep(exp, STREAM, CFGS, out, chunk=2)
    return res, n_traces, out


def _stream_alone(exp, task, cfg, stream):
    """One configuration by itself, allocated at its ceilings: a jitted scan over each cycle's
    samples (an a-priori prediction, then the update), no vmap, pieces or growth."""
    h = jax.tree_util.tree_map(lambda a: a[0], sw.pack(exp, [cfg]))
    learner = jlwpr.with_prior(None, make_prior(exp.model, cfg["prior"]), mode=cfg["mode"])

    def sample(st, xy):
        st, pred = learner.predict(st, xy[0])
        st, _ = learner.update(st, xy[0], xy[1])
        return st, (pred.mean - xy[1]) ** 2

    cycle = jax.jit(lambda st, x, y: jax.lax.scan(sample, st, (x, y)))
    state = jlwpr.growth.at_limits(init_lwpr(exp.settings, params=h))
    curves = {}
    for s in task.stages:
        var = np.var(np.asarray(stream.y[s]).reshape(-1, 6), axis=0)
        rows = []
        for c in range(task.cycles(s)):
            state, e2 = cycle(state, stream.x[s][c], stream.y[s][c])
            rows.append(np.mean(np.asarray(e2), axis=0) / var)
        curves[s] = np.stack(rows)
    return curves, np.asarray(jlwpr.num_rfs(state))


def _loop_alone(exp, task, cfg):
    """One configuration by itself as `sweeps.paper` runs a controller: `protocol.run_stage`,
    growing its learner between cycles."""
    h = jax.tree_util.tree_map(lambda a: a[0], sw.pack(exp, [cfg]))
    refs = sw.stage_refs(exp, task)
    loop = make_closed_loop(exp.robot, LoopConfig(controller="lwpr", prior=cfg["prior"],
                                                  mode=cfg["mode"], plant=task.plant))
    state = loop.init(refs[task.stages[0]].q[0], np.zeros(6), init_lwpr(exp.settings, params=h))
    curves = {}
    for s in task.stages:
        state, res = run_stage(loop, exp.model, exp.loop_params(), state, refs[s],
                               task.cycles(s))
        curves[s] = res.rms
    return curves, np.asarray(jlwpr.num_rfs(state.lwpr))


def test_sweep_equals_configurations_run_alone_and_compiles_once(exp, stream_sweep):
    res, n_traces, _ = stream_sweep
    assert len(res.rows) == 4  # the three asked for and the default
    assert res.n_computed == 4
    assert n_traces == 1  # two chunks of two at one store size: one trace and one compilation
    stream = sw.record_stream(exp, STREAM)
    base = sw.default_config(exp.settings)
    for cfg, row in zip(CFGS, res.rows, strict=False):
        curves, rfs = _stream_alone(exp, STREAM, sw.complete(cfg, base), stream)
        np.testing.assert_allclose(row["slow_curve"], curves["slow"].mean(1), rtol=1e-9)
        assert row["rfs_total"] == int(rfs.sum())
    assert [r["default"] for r in res.rows] == [False, False, False, True]


def test_a_sweep_grows_its_learners_together_with_the_results_of_their_ceilings(
        tmp_path, monkeypatch):
    """Learners that start at 64 slots per output and grow to hold an RF per sample (the absurd
    init_D; all configurations of a batch together) give the rows of learners allocated at
    their ceiling, 512, from the start."""
    monkeypatch.setattr(sweep_settings, "BATCH_CAPACITY", 64)
    exp = experiment(Settings(capacity=512, active_size=4))
    cfgs = [CFGS[0], CFGS[2]]
    res, n_traces = _sweep(exp, STREAM, cfgs, str(tmp_path), chunk=2, include_default=False)
    assert n_traces >= 2  # it compiled a piece at more than one store size
    stream = sw.record_stream(exp, STREAM)
    base = sw.default_config(exp.settings)
    for cfg, row in zip(cfgs, res.rows, strict=True):
        curves, rfs = _stream_alone(exp, STREAM, sw.complete(cfg, base), stream)
        assert row["refused_total"] == 0
        np.testing.assert_allclose(row["slow_curve"], curves["slow"].mean(1), rtol=1e-12)
        assert [row[f"rfs_j{j + 1}"] for j in range(6)] == rfs.tolist()
    assert res.rows[1]["rfs_total"] > 6 * 64  # more than the start held


def test_diverging_configuration_is_flagged_and_isolated(stream_sweep):
    res, _, _ = stream_sweep
    bad = res.rows[2]
    assert bad["init_D"] == 1e8
    assert bad["status"] == "diverged" and bad["score"] is None
    assert "nMSE > 10" in bad["reason"] and "slow cycle" in bad["reason"]
    assert bad["refused_total"] > 0
    good = [r for i, r in enumerate(res.rows) if i != 2]
    assert all(r["status"] == "ok" and np.isfinite(r["score"]) for r in good)
    assert sw.best_row(res.rows) in good


def test_resume_recomputes_nothing_already_in_the_results_file(exp, stream_sweep, tmp_path):
    res, _, _ = stream_sweep
    out = str(tmp_path)

    def interrupt(rows):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sw.run_sweep(exp, STREAM, CFGS, out, chunk=2, progress=False, on_chunk=interrupt)
    assert len(sw.read_rows(os.path.join(out, "sweep.jsonl"))) == 2  # the first chunk landed
    with open(os.path.join(out, "sweep.jsonl"), "a") as f:
        f.write('{"key": "torn')  # an interruption mid-write
    again = sw.run_sweep(exp, STREAM, CFGS, out, chunk=2, progress=False)
    assert again.n_computed == 2
    for a, b in zip(again.rows, res.rows, strict=True):
        assert a["key"] == b["key"]
        np.testing.assert_allclose(a["slow_curve"], b["slow_curve"], rtol=1e-12)
    done = sw.run_sweep(exp, STREAM, CFGS, out, chunk=2, progress=False)
    assert done.n_computed == 0 and done.compile_s == {}
    other = sw.Task(**{**STREAM.to_dict(), "stages": ("slow",), "n_cycles": (("slow", 3),
                                                                              ("fast", 1))})
    with pytest.raises(ValueError, match="different task"):
        sw.run_sweep(exp, other, CFGS, out, chunk=2, progress=False)


@pytest.mark.integration
def test_sharded_over_two_host_devices_equals_unsharded(stream_sweep):
    res, _, _ = stream_sweep
    code = (
        "import json, sys\n"
        "from dynamics.runtime import configure; configure()\n"
        "import jax\n"
        "assert jax.device_count() == 2, jax.devices()\n"
        "from sweeps import sweep as sw\n"
        "from sweeps.experiment import experiment\n"
        "from sweeps.settings import Settings\n"
        "from tests.sweeps.test_grid import STREAM, CFGS\n"
        "exp = experiment(Settings(capacity=16, active_size=4))\n"
        "r = sw.run_sweep(exp, STREAM, CFGS, sys.argv[1], chunk=2, progress=False)\n"
        "print(json.dumps([row['slow_curve'] for row in r.rows]))\n"
    )
    with_tmp = os.path.join(ROOT, ".pytest_sweep_2dev")
    try:
        out = run_python(code, with_tmp, xla_flags="--xla_force_host_platform_device_count=2")
    finally:
        subprocess.run(["rm", "-rf", with_tmp])
    curves = json.loads(out)
    for c, row in zip(curves, res.rows, strict=True):
        np.testing.assert_allclose(c, row["slow_curve"], rtol=1e-9)


GROW_TWO = (
    "import json, sys\n"
    "from dynamics.runtime import configure, host_devices\n"
    "host_devices(1); configure()\n"
    "import jax\n"
    "jax.distributed.initialize(sys.argv[1], 2, int(sys.argv[2]))\n"
    "from sweeps import settings, sweep as sw\n"
    "settings.BATCH_CAPACITY = 64\n"
    "from sweeps.experiment import experiment\n"
    "from tests.sweeps.test_grid import STREAM, CFGS\n"
    "exp = experiment(settings.Settings(capacity=512, active_size=4))\n"
    "r = sw.run_sweep(exp, STREAM, [CFGS[0], CFGS[2]], sys.argv[3], chunk=2, progress=False,\n"
    "                 include_default=False)\n"
    "print(json.dumps([[row['slow_curve'], row['rfs_total']] for row in r.rows]))\n"
)


@pytest.mark.integration
def test_two_processes_grow_their_learners_to_the_rows_of_one(tmp_path, monkeypatch):
    """A batch split over two processes (one device each) whose learners grow from 64 slots:
    the growth's counters are gathered from both, and the rows equal one process's."""
    monkeypatch.setattr(sweep_settings, "BATCH_CAPACITY", 64)
    exp = experiment(Settings(capacity=512, active_size=4))
    res, n_traces = _sweep(exp, STREAM, [CFGS[0], CFGS[2]], str(tmp_path / "one"), chunk=2,
                           include_default=False)
    assert n_traces >= 2
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("XLA_FLAGS", None)
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    procs = [subprocess.Popen([sys.executable, "-c", GROW_TWO, f"127.0.0.1:{port}", str(i),
                               str(tmp_path / "two")], env=env, cwd=ROOT, text=True,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE) for i in (0, 1)]
    outs = [p.communicate(timeout=900) for p in procs]
    for p, (_, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err[-3000:]
    for out, _ in outs:  # every process holds every row
        for (curve, rfs), row in zip(json.loads(out.strip().splitlines()[-1]), res.rows,
                                     strict=True):
            np.testing.assert_allclose(curve, row["slow_curve"], rtol=1e-12)
            assert rfs == row["rfs_total"]
    assert res.rows[1]["rfs_total"] > 6 * 64


@pytest.mark.slow  # compile-heavy: the closed loop, swept and alone (the stream sweep's equality runs by default)
def test_closed_loop_sweep_equals_configurations_run_alone(exp, tmp_path):
    task = sw.Task(kind="loop", stages=("slow",), n_cycles=(("slow", 2), ("fast", 1)), steps=60,
                   plant="native")
    cfgs = [dict(w_gen=0.1, kappa=1.0), dict(w_gen=0.4, kappa=20.0)]
    res = sw.run_sweep(exp, task, cfgs, str(tmp_path), chunk=2, progress=False,
                       include_default=False)
    assert res.n_computed == 2 and len(res.compile_s) == 1
    base = sw.default_config(exp.settings)
    for cfg, row in zip(cfgs, res.rows, strict=True):
        curves, rfs = _loop_alone(exp, task, sw.complete(cfg, base))
        np.testing.assert_allclose(row["slow_curve"], curves["slow"].mean(1), rtol=1e-9)
        assert row["rfs_total"] == int(rfs.sum())
        assert row["status"] == "ok" and row["slow_trained_avg"] < 5.0
    assert res.rows[0]["slow_curve"] != res.rows[1]["slow_curve"]


def test_configurations_are_validated_before_tracing(exp, tmp_path):
    with pytest.raises(ValueError, match="w_gen"):
        sw.run_sweep(exp, STREAM, [dict(w_gen=-0.1)], str(tmp_path), progress=False)
    with pytest.raises(ValueError, match="kappa"):
        sw.pack(exp, [sw.complete(dict(kappa=0.0), sw.default_config(exp.settings))])
    with pytest.raises(ValueError, match="unknown sweep axes"):
        sw.grid(w_gen=[0.1], lr=[1.0])
    with pytest.raises(ValueError, match="init_D"):
        sw.grid(init_D=[(1.0, 2.0)])
    assert len(sw.grid(w_gen=[0.1, 0.2], init_alpha=[1.0, 10.0, 100.0])) == 6
    r = sw.random_search(5, seed=3)
    assert len(r) == 5 and all(len(c["init_D"]) == 3 for c in r)
    assert r == sw.random_search(5, seed=3)


def test_best_configuration_file_is_accepted_by_paper(exp, stream_sweep):
    from sweeps.sweep import report as rep

    res, _, out = stream_sweep
    best = sw.best_row(res.rows)
    summary = rep.write_results(out, res, exp.settings, best)
    s = Settings.from_json(os.path.join(out, "best_config.json"))
    assert s.lwpr["w_gen"] == best["w_gen"] and s.kappa == best["kappa"]
    assert summary["n_diverged"] == 1
    with open(os.path.join(out, "sweep.csv")) as f:
        assert len(f.read().splitlines()) == 1 + len(res.rows)
    rep.fig_heatmaps(os.path.join(out, "h.png"), res.rows, "nMSE")
    rep.fig_sensitivity(os.path.join(out, "s.png"), res.rows, ("slow",), "nMSE")
    assert os.path.getsize(os.path.join(out, "h.png")) > 1000


@pytest.mark.slow
@pytest.mark.integration
def test_grid_command_end_to_end(tmp_path):
    from sweeps import grid

    out = str(tmp_path / "g")
    base = tmp_path / "base.json"  # small, and the base configuration is one of the grid's
    base.write_text(json.dumps({"capacity": 256, "lwpr": {**FORMER_LWPR, "init_alpha": 10.0}}))
    argv = ["--task", "stream", "--protocol", "smoke", "--stage", "slow", "--plant", "native",
            "--w-gen", "0.1,0.3", "--init-D", "2:50:0.5,8", "--init-alpha", "10",
            "--config", str(base), "--out", out, "--no-progress"]
    summary = grid.run(grid.parse_args(argv))
    assert summary["n_configs"] == 4
    for name in ("sweep.csv", "sweep.json", "sweep.jsonl", "best_config.json",
                 "heatmap_full.png", "sensitivity.png"):
        assert os.path.exists(os.path.join(out, name)), name
