"""The closed loop's prediction cutoff and the active-set search, measured side by side.

Usage::

    python -m benchmarks.bench_loop_search [--slow 3] [--fast 3] [--capacity 4096]
                                            [--plant brax|native|mjx] [--out FILE.json]

The paper's learner (Taylor RFs from the +10 % full model) runs the closed loop of
``python -m sweeps.paper``: ``--slow`` slow then ``--fast`` fast asterisk cycles from an empty
model with room for ``--capacity`` RFs per output, in three variants:

- ``cutoff 0, all slots``: every step reads every slot, to predict and to update;
- ``cutoff 0, search``: the update finds its active set among the search's candidates, the
  prediction (cutoff 0) still reads every slot;
- ``cutoff 0.001, search``: both use the candidates (the reference's cutoff: RFs with
  w ≤ 0.001 do not contribute).

It prints and writes (``--out``) per variant the wall time per control step of each stage (of
a second run from the same start, so without compilation), the RMS joint error (deg) of every
cycle, the RFs at the end, the search's size at the end and its steps that read all slots
(in the second run); the first
two variants must give the same errors (the search is exact), the third shows what the cutoff
changes. One XLA thread (``NPROC=1``), float64.
"""

from __future__ import annotations

import argparse
import functools
import json
import sys

from dynamics.runtime import configure

configure(threads=1)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import dynamics  # noqa: E402
import jlwpr  # noqa: E402
from benchmarks.timing import machine, timed  # noqa: E402
from sweeps import protocol as proto  # noqa: E402
from sweeps.closed_loop import DT_CONTROL, LoopConfig, LoopParams, Reference, make_closed_loop  # noqa: E402,E501
from sweeps.control import default_gains  # noqa: E402
from sweeps.settings import Settings, init_lwpr, normalisation  # noqa: E402
from sweeps.trajectory import SPEEDS, joint_trajectory  # noqa: E402

VARIANTS = {
    "cutoff 0, all slots": (0.0, False),
    "cutoff 0, search": (0.0, True),
    "cutoff 0.001, search": (0.001, True),
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--slow", type=int, default=3)
    p.add_argument("--fast", type=int, default=3)
    p.add_argument("--capacity", type=int, default=4096)
    p.add_argument("--plant", choices=("brax", "native", "mjx"), default="brax")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    settings = Settings(capacity=a.capacity)
    robot = dynamics.puma560()
    model = dynamics.perturb(robot, scale=settings.model_scale)
    refs = {}
    for speed in ("slow", "fast"):
        refs[speed] = joint_trajectory(robot, SPEEDS[speed], DT_CONTROL)[0]
    slow = refs["slow"]
    tau = jax.vmap(lambda x, y, z: dynamics.inverse_dynamics(model, x, y, z))(
        slow.q, slow.qd, slow.qdd)
    norm_in, norm_out = normalisation(slow, np.abs(np.asarray(tau)).max(0))
    params = LoopParams(default_gains(model, slow.q[0], omega=settings.omega, zeta=settings.zeta))
    out = {}
    for name, (cutoff, search) in VARIANTS.items():
        loop = make_closed_loop(robot, LoopConfig(prior="full", plant=a.plant, cutoff=cutoff))
        lw = init_lwpr(settings, norm_in, norm_out)
        if search:  # the closed loop's learner starts without it (sweeps.settings.init_lwpr);
            # 128 candidates per output is where `jlwpr.init` starts
            lw = jlwpr.growth.resize(lw, search_size=128)
        start = loop.init(slow.q[0], jnp.zeros(6), lw)
        row = dict(cutoff=cutoff, search=search)
        for run in range(2):  # the first run compiles every size the model grows through
            state = start
            for speed, n in (("slow", a.slow), ("fast", a.fast)):
                tr = refs[speed]
                ref = Reference(tr.q, tr.qd, tr.qdd)
                stage = functools.partial(proto.run_stage, chunk=864)
                timing = timed(stage, loop, model, params, state, ref, n, repeat=0)  # one call
                (state, res), wall = timing.result, timing.first_s
                steps = n * tr.q.shape[0]
                key = speed if run else f"{speed}_first_run"
                row[key] = dict(us_per_step=1e6 * wall / steps, wall_s=wall,
                                compile_s=timing.compile_s,
                                rms_deg=np.asarray(res.rms).mean(axis=-1).tolist())
        lw = state.lwpr
        row.update(rfs=np.asarray(jlwpr.num_rfs(lw)).tolist(),
                   refused=np.asarray(lw.n_refused).tolist(),
                   search_size=lw.config.search_size,
                   full_reads=int(lw.search.n_full))
        out[name] = row
        print(f"{name:<22} slow {row['slow']['us_per_step']:7.0f} us/step  fast "
              f"{row['fast']['us_per_step']:7.0f} us/step  RFs {row['rfs']}  search "
              f"{row['search_size']} ({row['full_reads']} steps read all slots)", flush=True)
        print("   RMS deg per cycle: slow", np.round(row["slow"]["rms_deg"], 3).tolist(),
              " fast", np.round(row["fast"]["rms_deg"], 3).tolist(), flush=True)
    meta = dict(plant=a.plant, slow=a.slow, fast=a.fast, capacity=a.capacity, **machine())
    if a.out:
        with open(a.out, "w") as f:
            json.dump(dict(meta=meta, results=out), f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
