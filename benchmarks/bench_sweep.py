"""Sweep throughput: configurations x simulated seconds per wall second, by sweep size.

Usage::

    python -m benchmarks.bench_sweep [--sizes 1,8,32,64] [--task loop|stream] [--plant native]
                                     [--cycles 1] [--cpu-devices 2] [--at-ceiling]
                                     [--out benchmarks/results_sweep.json]

Each size C runs C configurations (w_gen and init_alpha varied; the LWPR full-prior controller
on ``--cycles`` fast asterisk cycles, 2.16 s each, from empty learners) as one batch of
`sweeps.sweep.run_batch`, sharded over all devices, exactly as a sweep runs it: the learners
start at ``BATCH_CAPACITY`` slots per output and grow together between pieces. ``--at-ceiling``
adds the same batch with learners allocated at their ceiling (``settings.capacity``), the cost
of a sweep that does not grow. Compile time (AOT, every store size the batch visits) is measured
apart; the run is timed on the second call, which starts every piece at the size the first
call ran it at (``plan``), and the first call's run (its time less the compilations: a sweep's
first batch, which reruns the pieces that overflowed) is printed beside it. vmap efficiency = C x time(1) / time(C). Prints the
figures and writes them as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from dynamics.runtime import configure, host_devices


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,8,32,64")
    ap.add_argument("--task", choices=("loop", "stream"), default="loop")
    ap.add_argument("--plant", choices=("brax", "native", "mjx"), default="native")
    ap.add_argument("--cycles", type=int, default=1, help="fast asterisk cycles per configuration")
    ap.add_argument("--config", default=None, help="base settings JSON")
    ap.add_argument("--at-ceiling", action="store_true",
                    help="also run every batch with learners allocated at their ceiling")
    ap.add_argument("--cpu-devices", type=int, default=1,
                    help="split the CPU into N host devices (the configurations are sharded)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results_sweep.json"))
    args = ap.parse_args(argv)
    host_devices(args.cpu_devices)  # before JAX starts
    configure()
    import numpy as np

    from benchmarks.timing import machine, timed
    from sweeps import settings
    from sweeps import sweep as sw
    from sweeps.experiment import experiment
    from sweeps.settings import Settings

    exp = experiment(Settings.from_json(args.config))
    task = sw.Task(kind=args.task, stages=("fast",), n_cycles=(("slow", 1), ("fast", args.cycles)),
                   plant=args.plant)
    sim_s = args.cycles * exp.t_cycle["fast"]
    stream = sw.record_stream(exp, task) if task.kind == "stream" else None
    base = sw.default_config(exp.settings)
    mesh = sw.config_mesh()
    starts = {"grown": settings.BATCH_CAPACITY}
    if args.at_ceiling:
        starts["ceiling"] = exp.settings.capacity
    results = []
    for C in (int(v) for v in args.sizes.split(",")):
        size = max(1, -(-C // mesh.size)) * mesh.size
        cfgs = [sw.complete(dict(w_gen=float(w), init_alpha=float(a)), base) for w, a in
                zip(np.linspace(0.05, 0.3, size), np.geomspace(1.0, 100.0, size), strict=True)]
        h = sw.pack(exp, cfgs)
        for variant, start in starts.items():
            settings.BATCH_CAPACITY = start
            b = sw.batched(sw.make_program(exp, task, "full", stream), mesh)
            run = timed(lambda h, b=b: sw.run_batch(b, task, h), h, repeat=1)
            out, wall = run.result, run.steady_s
            ok = int(np.isfinite(np.asarray(out.curves["fast"])).all(axis=(1, 2)).sum())
            first = run.first_s - b.compile_s
            r = dict(variant=variant, configs=size, compile_s=b.compile_s,
                     store_sizes=b.run.sizes, run_s=wall, first_run_s=first, sim_s=sim_s,
                     throughput=size * sim_s / wall, finite=ok,
                     rfs_max=int(np.asarray(out.rfs).max()))
            results.append(r)
            print(f"{variant:7s} C={size:3d}: compile {b.compile_s:6.1f} s ({b.run.sizes} store "
                  f"sizes), run {wall:7.2f} s (first batch {first:7.2f} s), "
                  f"{r['throughput']:7.2f} config x sim-s / s, {r['rfs_max']} RFs per output "
                  "at most", flush=True)
    for variant in starts:
        rs = [r for r in results if r["variant"] == variant]
        t1 = rs[0]["run_s"] / rs[0]["configs"]
        for r in rs:
            r["vmap_efficiency"] = r["configs"] * t1 / r["run_s"]
            print(f"{variant:7s} C={r['configs']:3d}: vmap efficiency {r['vmap_efficiency']:.2f} "
                  f"(C x time(1) / time(C))")
    info = dict(task=args.task, plant=args.plant, cycles=args.cycles, **machine(),
                results=results)
    with open(args.out, "w") as f:
        json.dump(info, f, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
