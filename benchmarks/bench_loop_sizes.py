"""What a size of the closed loop's store costs: its compilation, and a control step after it.

Usage::

    python -m benchmarks.bench_loop_sizes [--capacities 1024,2048,4096] [--controller full]
                                          [--plant brax|native|mjx] [--out FILE.json]

For each capacity (RF slots per output) the LWPR controller's loop chunk of
``python -m sweeps.paper`` (864 control steps of the slow asterisk, the experiment's default
learner, float64, one XLA thread) is compiled (``jit.lower().compile()``, timed) and then run
twice from an empty model; the faster run gives µs per step. Every step reads every slot
(cutoff 0), so the step's cost follows the capacity, and every size a growing model passes
through is one such compilation (docs/growth.md).
"""

from __future__ import annotations

import argparse
import json
import sys

from dynamics.runtime import configure

configure(threads=1)

import jax.numpy as jnp  # noqa: E402

import jlwpr  # noqa: E402
from benchmarks.timing import compiled, machine, timed  # noqa: E402
from sweeps.cli import controller_names  # noqa: E402
from sweeps.closed_loop import DT_CONTROL, Reference, make_closed_loop  # noqa: E402
from sweeps.experiment import experiment  # noqa: E402
from sweeps.paper import loop_configs  # noqa: E402
from sweeps.settings import init_lwpr  # noqa: E402

CHUNK = 864


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--capacities", default="1024,2048,4096")
    p.add_argument("--controller", default="full")
    p.add_argument("--plant", choices=("brax", "native", "mjx"), default="brax")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    exp = experiment()  # the experiment's robot, model, gains and normalisation
    params = exp.loop_params()
    cfg = loop_configs(controller_names(a.controller), a.plant)[-1]
    loop = make_closed_loop(exp.robot, cfg)
    piece = Reference(*(x[:CHUNK] for x in exp.refs["slow"]))
    rows = []
    for K in map(int, a.capacities.split(",")):
        lw = jlwpr.growth.resize(init_lwpr(exp.settings, exp.norm_in, exp.norm_out), capacity=K)
        s0 = loop.init(piece.q[0], jnp.zeros(exp.robot.n), lw)
        run_k, t_compile = compiled(loop.run, exp.model, params, s0, piece)
        run = timed(run_k, exp.model, params, s0, piece, repeat=2)
        us = 1e6 * run.steady_s / CHUNK
        rows.append(dict(capacity=K, compile_s=t_compile, us_per_step=us,
                         realtime=1e6 * DT_CONTROL / us))
        print(f"{cfg.name}  {K:6d} slots per output: compile {t_compile:5.1f} s, "
              f"{us:7.0f} us per step ({rows[-1]['realtime']:.2f}x real time)", flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(dict(meta=dict(plant=a.plant, controller=cfg.name, **machine()),
                           results=rows), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
