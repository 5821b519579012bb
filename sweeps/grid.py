"""Hyperparameter sweeps over whole closed-loop runs: ``python -m sweeps.grid`` (``jlwpr-grid``).

Runs a grid (default) or a random search (``--random N``) over ``w_gen``, ``init_D`` (a scalar
or ``q:qd:qdd`` block values, normalised units), ``init_alpha``, and optionally ``penalty`` and
the prior's strength ``kappa``, for each of the ``--controllers`` (as in ``sweeps.paper``);
every configuration runs the closed loop of ``--protocol`` (``--task loop``, ``--stage`` for
one stage) or the learner alone on a recorded CT stream (``--task stream``), all configurations
of a controller as one compiled ``vmap``, its configuration axis sharded over all JAX devices. Writes to ``--out`` (default
``results/sweep``): ``sweep.jsonl`` (resumable: rerunning skips what is there), ``sweep.csv``,
``sweep.json``, ``best_config.json`` (for ``python -m sweeps.paper --config``), heatmaps and the
sensitivity plot. Details: `sweeps.sweep`. ``--sample observed|desired`` (the learning sample's
acceleration, docs/experiment.md §5) is a base setting: every configuration learns from it, it
is in the results' digest (a folder of one reading refuses the other) and in
``best_config.json``.

Example (27 configurations, slow stage of the quick protocol, native plant)::

    python -m sweeps.grid --stage slow --plant native \\
        --w-gen 0.025,0.05,0.1 --init-D 2:50:0.5,8:200:2,32:800:8 --init-alpha 1,10,100
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from jlwpr._src import checks
from sweeps import cli
from sweeps.cli import floats as _floats

DEFAULT_GRID = dict(
    w_gen="0.025,0.05,0.1",  # the default (0.05) x 1/2, 1, 2
    init_D="2:50:0.5,8:200:2,32:800:8",  # the default (8:200:2) x 1/4, 1, 4
    init_alpha="1,10,100",
)


def _positive_int(text: str) -> int:
    try:
        n = int(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from err
    if not checks.is_whole(n, 1):
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {n}")
    return n


def _positive_float(text: str) -> float:
    try:
        x = float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from err
    if not checks.is_positive(x):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text!r}")
    return x


def _controllers(text: str) -> list[tuple[str, str]]:
    """``--controllers``: at least one, as (prior, mode) pairs (`sweeps.cli.controller_names`)."""
    from sweeps.settings import InputError

    try:
        names = cli.controller_names(text)
    except InputError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return [cli.split_controller(n) for n in names]


def _env_int(name: str) -> int | None:
    v = os.environ.get(name)
    return None if v in (None, "") else int(v)


def _init_Ds(text: str) -> list:
    """Comma-separated `sweeps.settings.InitD` values (``0.5`` or ``q:qd:qdd``)."""
    from sweeps.settings import init_D_value

    try:
        out = [init_D_value(v.strip()) for v in text.split(",") if v.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    if not out:
        raise argparse.ArgumentTypeError(f"expected at least one init_D value, got {text!r}")
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m sweeps.grid", description=__doc__.split("\n")[0])
    p.add_argument("--task", choices=("loop", "stream"), default="loop",
                   help="closed loop (default) or the learner alone on a recorded CT stream")
    cli.add_protocol(p, "cycle counts of Table 1's protocol (quick: 3 slow + 3 fast cycles)")
    p.add_argument("--stage", choices=("both", "slow", "fast"), default="both")
    p.add_argument("--controllers", type=_controllers, default=[("full", "taylor")],
                   help="comma-separated LWPR controllers, each swept: prior kinds (full, rbd, "
                        "gravity, none), suffix -residual for the residual mode (default: full)")
    cli.add_plant_and_friction(p)
    cli.add_sample(p)
    p.add_argument("--w-gen", type=_floats, default=None, help=f"default {DEFAULT_GRID['w_gen']}")
    p.add_argument("--init-D", type=_init_Ds, default=None,
                   help=f"default {DEFAULT_GRID['init_D']}")
    p.add_argument("--init-alpha", type=_floats, default=None,
                   help=f"default {DEFAULT_GRID['init_alpha']}")
    p.add_argument("--penalty", type=_floats, default=None, help="default: the base settings'")
    p.add_argument("--kappa", type=_floats, default=None, help="default: the base settings'")
    p.add_argument("--random", type=_positive_int, default=None, metavar="N",
                   help="random search of N configurations instead of the grid")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chunk", type=_positive_int, default=None,
                   help="configurations per compiled call (rounded up to a multiple of the "
                        "device count; bounds memory); default: one per device on a CPU, "
                        "8 per device on an accelerator")
    p.add_argument("--config", default=None, help="base settings JSON (sweeps.settings)")
    p.add_argument("--out", default=os.path.join("results", "sweep"))
    p.add_argument("--fresh", action="store_true", help="discard the results in --out")
    p.add_argument("--diverge-at", type=_positive_float, default=None,
                   help="flag errors above this (default 30 deg; stream: nMSE 10)")
    p.add_argument("--cpu-devices", type=_positive_int, default=os.cpu_count() or 1,
                   help="split the CPU into N host devices so that N shards run in parallel "
                        "(default: one per core; ignored by accelerator backends)")
    p.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize(): one process per host (or per "
                        "device group); process 0 writes --out (docs/sweep_notes.md)")
    p.add_argument("--coordinator", default=os.environ.get("JLWPR_COORDINATOR"),
                   metavar="HOST:PORT",
                   help="with --distributed: process 0's address (env JLWPR_COORDINATOR; "
                        "default: what JAX detects, e.g. under SLURM)")
    p.add_argument("--num-processes", type=_positive_int,
                   default=_env_int("JLWPR_NUM_PROCESSES"),
                   help="with --distributed: number of processes (env JLWPR_NUM_PROCESSES)")
    p.add_argument("--process-id", type=int, default=_env_int("JLWPR_PROCESS_ID"),
                   help="with --distributed: this process's index, 0 writes the results "
                        "(env JLWPR_PROCESS_ID)")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    given = [a for a in ("coordinator", "num_processes", "process_id")
             if getattr(args, a) is not None]
    if given and not args.distributed:
        p.error("--coordinator, --num-processes and --process-id (or their JLWPR_* environment "
                "variables) need --distributed")
    if args.distributed and given and len(given) < 3:
        p.error("--distributed: give all of --coordinator, --num-processes and --process-id, "
                "or none (then JAX detects the cluster)")
    if args.process_id is not None and not 0 <= args.process_id < args.num_processes:
        p.error(f"--process-id must lie in [0, {args.num_processes}), got {args.process_id}")
    return args


def configurations(args) -> list[dict]:
    """The configurations the arguments ask for."""
    from sweeps.sweep.space import grid, random_search

    if args.random is not None:
        axes = ["w_gen", "init_D", "init_alpha"] + [
            a for a in ("penalty", "kappa") if getattr(args, a) is not None]
        return random_search(args.random, args.seed, axes=axes, controllers=args.controllers)
    axes = dict(
        w_gen=_floats(DEFAULT_GRID["w_gen"]) if args.w_gen is None else args.w_gen,
        init_D=_init_Ds(DEFAULT_GRID["init_D"]) if args.init_D is None else args.init_D,
        init_alpha=(_floats(DEFAULT_GRID["init_alpha"]) if args.init_alpha is None
                    else args.init_alpha),
    )
    for a in ("penalty", "kappa"):
        if getattr(args, a) is not None:
            axes[a] = getattr(args, a)
    return [c for prior, mode in args.controllers
            for c in grid(**axes, prior=[prior], mode=[mode])]


def check_values(args, settings) -> None:
    """Each value of the axes given on the command line (``--w-gen``, ``--init-D``,
    ``--init-alpha``, ``--penalty``, ``--kappa``) with the base ``settings``, by the validators
    of one configuration's settings (`sweeps.sweep.space.settings_for`, `Settings.check`: the
    ranges of `jlwpr.make_params`), before anything compiles.

    Raises:
      InputError: naming the option and the value, on one out of range (``--w-gen 1.5``).
    """
    from sweeps.settings import InputError, init_D_label
    from sweeps.sweep.space import TRACED, settings_for

    for axis in TRACED:
        for v in getattr(args, axis) or ():
            try:
                settings_for(settings, {axis: v}).check()
            except InputError as err:
                label = init_D_label(v) if axis == "init_D" else f"{v:g}"
                raise InputError(f"--{axis.replace('_', '-')} {label}: {err}") from None


def run(args) -> dict | None:
    """Run the sweep of ``args``; returns the JSON summary (``sweep.json``), or None in a
    process other than process 0 (which alone writes and summarises).

    Raises:
      InputError: on bad settings, configurations, axis values (`check_values`) or results
        folder (`sweeps.cli.check_out`), before anything compiles.
    """
    import contextlib

    from dynamics.runtime import compilation_cache_dir, configure, host_devices

    host_devices(args.cpu_devices)
    configure(compilation_cache=compilation_cache_dir())
    import jax

    if args.distributed:
        jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id)

    from sweeps.experiment import experiment
    from sweeps.settings import InputError
    from sweeps.sweep import report as rep
    from sweeps.sweep.results import sweep_lock
    from sweeps.sweep.run import run_sweep
    from sweeps.sweep.scoring import best_row
    from sweeps.sweep.task import protocol_task

    t0 = time.time()
    settings = cli.settings(args)
    task = protocol_task(args.protocol, args.stage, kind=args.task, plant=args.plant,
                         diverge_at=args.diverge_at)
    try:
        cfgs = configurations(args)
    except ValueError as err:
        raise InputError(str(err)) from None
    check_values(args, settings)
    writer = jax.process_index() == 0
    if writer:
        cli.check_out(args.out)
    exp = experiment(settings)
    chunk = args.chunk or (1 if jax.default_backend() == "cpu" else 8) * jax.device_count()
    with sweep_lock(args.out) if writer else contextlib.nullcontext():
        res = run_sweep(exp, task, cfgs, args.out, chunk=chunk, fresh=args.fresh,
                        progress=not args.no_progress, lock=False)
        if not writer:
            return None
        best = best_row(res.rows)
        sim_s = sum(task.cycles(s) * exp.t_cycle[s] for s in task.stages)
        summary = dict(devices=[str(d) for d in jax.devices()], backend=jax.default_backend(),
                       processes=jax.process_count(), sim_s_per_config=sim_s,
                       total_wall_s=time.time() - t0)
        if res.n_computed:
            summary["throughput"] = res.n_computed * sim_s / res.run_s
        summary = rep.write_results(args.out, res, settings, best, summary)
    units = task.units
    summary["markdown"] = rep.top_table(res.rows, task.stages, units)
    if not args.no_figures:
        for name in dict.fromkeys(map(rep.controller_of, res.rows)):
            rows = [r for r in res.rows if rep.controller_of(r) == name]
            rep.fig_heatmaps(os.path.join(args.out, f"heatmap_{name}.png"), rows, units,
                             f"{task.kind}, {'+'.join(task.stages)}, {name}")
        rep.fig_sensitivity(os.path.join(args.out, "sensitivity.png"), res.rows, task.stages,
                            units)
    return summary


def print_summary(summary: dict, out: str) -> None:
    print(summary["markdown"])
    n, c = summary["n_configs"], summary["n_computed"]
    print(f"{n} configurations ({c} computed now, {n - c} from the results file), "
          f"{summary['n_diverged']} diverged")
    for name, t in summary["compile_s"].items():
        print(f"compile ({name}): {t:.1f} s")
    if "throughput" in summary:
        print(f"run {summary['run_s']:.1f} s: {summary['throughput']:.2f} configuration x "
              f"simulated seconds per wall second on {summary['backend']} "
              f"({len(summary['devices'])} device(s))")
    best, default = summary["best"], summary["default"]
    if best is not None and default is not None and default.get("score"):
        print(f"best score {best['score']:.4g} against the default's {default['score']:.4g} "
              f"({best['score'] / default['score']:.2f} of it)")
    if best is not None:
        from sweeps.sweep.report import controller_of

        ctrl = controller_of(best)
        print(f"best configuration: {os.path.join(out, 'best_config.json')} "
              f"(python -m sweeps.paper --config {os.path.join(out, 'best_config.json')} "
              f"--controllers {ctrl})")
    print(f"results in {os.path.abspath(out)}/")


def main(argv=None) -> int:
    """Console entry point (``jlwpr-grid``)."""
    from sweeps.settings import InputError

    args = parse_args(argv)
    try:
        summary = run(args)
    except InputError as err:
        print(f"python -m sweeps.grid: error: {err}", file=sys.stderr)
        return 2
    if summary is None:
        print("done; process 0 writes the results")
        return 0
    print_summary(summary, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
