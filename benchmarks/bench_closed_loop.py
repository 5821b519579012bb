"""Closed-loop speed: simulated seconds per wall second for CT and each LWPR controller.

Usage::

    python -m benchmarks.bench_closed_loop [--plant brax|native|mjx] [--cycles 2] [--repeat 3]
                                            [--sample observed|desired] [--cutoff C]
                                            [--config FILE.json] [--out FILE.json]

One run at a time on the CPU; compile time is measured separately (``jit.lower().compile()``),
then ``--cycles`` slow cycles (10.8 s each) are run from a fresh model in chunks of 864 control
steps (the loop of ``python -m sweeps.paper``). The LWPR cost grows with the number of RFs, so
the figure is for a model that starts empty and learns during the timed cycles. The run is
repeated ``--repeat`` times from the same start after a first run (its compile time counted
apart) and the fastest is reported (the machine's other tenants steal CPU time at random).
Then the trained model's step is split: one more slow cycle from the trained state as it is
(plant, prediction and update), without learning (plant and prediction) and CT's (plant and
the prior model), each the fastest of ``--repeat``, give µs per step of the plant, the
prediction and the update at the trained size. XLA
runs with one intra-op thread (``NPROC=1``, see
`dynamics.runtime.configure`) unless ``NPROC`` is set.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

from dynamics.runtime import configure

configure(threads=1)  # one intra-op thread unless NPROC is set (dynamics.runtime.configure)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import dynamics  # noqa: E402
from benchmarks.timing import compiled, machine, timed  # noqa: E402
from sweeps import protocol as proto  # noqa: E402
from sweeps.cli import controller_names  # noqa: E402
from sweeps.closed_loop import DT_CONTROL, LoopParams, Reference, make_closed_loop  # noqa: E402
from sweeps.control import default_gains  # noqa: E402
from sweeps.paper import loop_configs  # noqa: E402
from sweeps.settings import SAMPLES, Settings, init_lwpr, normalisation  # noqa: E402
from sweeps.trajectory import SPEEDS, joint_trajectory  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--plant", choices=("brax", "native", "mjx"), default="brax")
    p.add_argument("--cycles", type=int, default=2)
    p.add_argument("--controllers", default="full,gravity,none,full-residual")
    p.add_argument("--config", default=None)
    p.add_argument("--out", default=None)
    p.add_argument("--sample", choices=SAMPLES, default=None,
                   help="the learning sample's reading (default: the --config file's)")
    p.add_argument("--cutoff", type=float, default=None,
                   help="the prediction's cutoff (default: LoopConfig's)")
    p.add_argument("--repeat", type=int, default=3,
                   help="runs per controller; the fastest is reported (shared machines)")
    a = p.parse_args(argv)
    settings = Settings.from_json(a.config)
    if a.sample is not None:
        settings = dataclasses.replace(settings, sample=a.sample)
    robot = dynamics.puma560()
    model = dynamics.perturb(robot, scale=settings.model_scale)
    traj, _ = joint_trajectory(robot, SPEEDS["slow"], DT_CONTROL)
    ref = Reference(traj.q, traj.qd, traj.qdd)
    tau = jax.vmap(lambda x, y, z: dynamics.inverse_dynamics(model, x, y, z))(traj.q, traj.qd, traj.qdd)
    norm_in, norm_out = normalisation(traj, np.abs(np.asarray(tau)).max(0))
    params = LoopParams(default_gains(model, traj.q[0], omega=settings.omega, zeta=settings.zeta))
    chunk = 864
    out = {}
    first = Reference(*(x[:chunk] for x in ref))
    for cfg in loop_configs(controller_names(a.controllers), a.plant, settings.sample):
        if cfg.controller == "lwpr" and a.cutoff is not None:
            cfg = dataclasses.replace(cfg, cutoff=a.cutoff)
        loop = make_closed_loop(robot, cfg)
        lw = init_lwpr(settings, norm_in, norm_out) if cfg.controller == "lwpr" else None
        s0 = loop.init(traj.q[0], jnp.zeros(6), lw)
        _, t_compile = compiled(loop.run, model, params, s0, first)
        run = timed(lambda s0=s0, loop=loop: proto.run_stage(loop, model, params, s0, ref, a.cycles,
                                                             chunk=chunk),
                    repeat=max(1, a.repeat))
        wall, walls, res = run.steady_s, list(run.times), run.result[1]
        sim = a.cycles * 10.8
        row = dict(compile_s=t_compile, wall_s=wall, sim_s=sim, realtime=sim / wall,
                   us_per_step=wall / (sim * 400) * 1e6, wall_s_runs=walls,
                   final_rfs=np.asarray(res.n_rfs[-1]).tolist())
        # the trained model's step, with and without its update (one slow cycle each)
        trained = run.result[0]
        for key, c in (("trained_us_per_step", cfg),
                       ("trained_no_update_us_per_step", dataclasses.replace(cfg, learn=False))):
            if cfg.controller == "ct" and key != "trained_us_per_step":
                continue
            lp = make_closed_loop(robot, c)
            t = timed(lambda lp=lp, s=trained: proto.run_stage(lp, model, params, s, ref, 1, chunk=chunk),
                      repeat=max(1, a.repeat)).steady_s
            row[key] = t / (10.8 * 400) * 1e6
        out[cfg.name] = row
        split = ""
        if cfg.controller == "lwpr" and "ct" in out:
            plant = out["ct"]["trained_us_per_step"]
            row["split_us"] = dict(plant_and_prior=plant,
                                   prediction=row["trained_no_update_us_per_step"] - plant,
                                   update=row["trained_us_per_step"]
                                   - row["trained_no_update_us_per_step"])
            split = ("   trained: plant {plant_and_prior:5.0f} + prediction {prediction:5.0f}"
                     " + update {update:5.0f} us").format(**row["split_us"])
        print(f"{cfg.name:<22} compile {t_compile:6.1f} s   {sim / wall:6.2f} sim-s/wall-s   "
              f"{row['us_per_step']:7.0f} us/step   RFs {row['final_rfs']}{split}", flush=True)
    meta = dict(plant=a.plant, cycles=a.cycles, cutoff=a.cutoff, settings=settings.to_dict(),
                intra_op_threads=os.environ.get("NPROC", "all cores"), **machine())
    if a.out:
        with open(a.out, "w") as f:
            json.dump(dict(meta=meta, results=out), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
