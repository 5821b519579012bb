"""Reproduce the paper's Tables 1 and 2 and Fig. 2: ``python -m sweeps.paper [--quick]``.

Runs CT and the LWPR controllers (full, gravity and no prior; the full prior in the residual mode)
on the slow then the fast asterisk, learning online at 400 Hz, and writes to ``--out``:
``table1.md/.csv/.json``, ``table2.*``, ``fig2_asterisk.png``, ``learning_curves_table{1,2}.png``,
``rfs.png``, ``summary.json`` (settings, runtimes, all per-cycle RMS curves, and ``shape``: for
each claim of the paper whether it holds, ours and the paper's numbers, `sweeps.report.shape`).
``--friction`` chooses the reading of the paper's friction (eq. 9), `sweeps.settings`.

Each learner runs the slow trajectory for the longer of the two tables' slow stages; the state
after Table 1's slow stage is branched off for Table 1's fast stage, the slow run then continues
to Table 2's slow stage and its fast stage (the same numbers as two separate runs, less work).

Every input is validated and ``--out`` created before any work (bad input: exit status 2); the
tables and ``summary.json`` are rewritten after every controller; a controller whose RMS error
is non-finite or above `sweeps.protocol.DIVERGE_DEG` (30 deg) is flagged there and the exit
status is 1.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m sweeps.paper", description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="shortened protocol (slow 21.6/32.4 s, fast 4.32/6.48 s of training)")
    p.add_argument("--smoke", action="store_true",
                   help="a minimal protocol for tests (1 slow + 1 fast training cycle)")
    p.add_argument("--plant", choices=("brax", "native"), default="brax")
    p.add_argument("--friction", choices=("rtb", "eq9", "none"), default=None,
                   help="reading of the paper's friction (eq. 9) for the robot, the priors and "
                        "CT: rtb (RTB's rne, |G| Tc and G^2 B at the joint), eq9 (RTB's Tc and B "
                        "as they stand), none; overrides the settings file (default there: rtb)")
    p.add_argument("--out", default="results", help="results folder (default: results/)")
    p.add_argument("--config", default=None, help="JSON file of settings (sweeps.settings)")
    p.add_argument("--controllers", default="full,gravity,none,full-residual",
                   help="comma-separated LWPR priors (full, rbd, gravity, none; "
                        "suffix -residual for the residual mode)")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


MODES = ("taylor", "residual")


def controller_names(text: str) -> list[str]:
    """The LWPR controllers of ``--controllers`` (``prior`` or ``prior-residual``), validated.

    Raises:
      InputError: on an unknown prior kind or mode.
    """
    from dynamics.priors import PRIOR_KINDS
    from sweeps.settings import InputError

    names = [n.strip() for n in text.split(",") if n.strip()]
    for n in names:
        prior, _, mode = n.partition("-")
        if prior not in PRIOR_KINDS or (mode or "taylor") not in MODES:
            raise InputError(f"unknown controller {n!r} in --controllers: a prior kind of "
                             f"{PRIOR_KINDS}, optionally with the suffix -residual")
    return list(dict.fromkeys(names))


def check_out(path: str) -> None:
    """Create the results folder and check that files can be written there.

    Raises:
      InputError: if it cannot be created or written.
    """
    import tempfile

    from sweeps.settings import InputError

    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write_check_"):
            pass
    except OSError as err:
        raise InputError(f"cannot write the results folder {path}: "
                         f"{err.strerror or err}") from None


def prepare(args):
    """Validate every input and create ``--out``, before any work; returns the `Settings`.

    Raises:
      InputError: on a bad setting, controller name or results folder.
    """
    from sweeps.settings import Settings

    overrides = {"friction": args.friction} if args.friction else None
    settings = Settings.from_json(args.config, overrides).check(args.config)
    controller_names(args.controllers)
    check_out(args.out)
    return settings


def _loop_configs(names, plant):
    from sweeps.closed_loop import LoopConfig

    cfgs = [LoopConfig(controller="ct", plant=plant)]
    for n in names:
        prior, _, mode = n.partition("-")
        cfgs.append(LoopConfig(controller="lwpr", prior=prior, mode=mode or "taylor", plant=plant))
    return cfgs


def write_outputs(out: str, protocols, results: dict, summary: dict) -> list[str]:
    """The tables and ``summary.json`` of the controllers run so far (atomic writes); returns the
    Markdown tables. ``summary`` gets ``tables`` and ``diverged`` (controller -> reason)."""
    from sweeps import report
    from sweeps.protocol import DIVERGE_DEG

    titles = {"table1": "Table 1: full prior", "table2": "Table 2: gravity-only prior"}
    mds, rows_all, diverged = [], {}, {}
    for p in protocols:
        rows = report.table_rows(p.name, results[p.name], p)
        rows_all[p.name] = rows
        mds.append(report.write_table(out, p.name, rows, titles[p.name]))
        for r in rows:
            if r["status"] != "ok":
                diverged.setdefault(r["controller"], f"{p.name}: {r['reason']}")
    summary.update(tables=rows_all, diverged=diverged, diverge_at_deg=DIVERGE_DEG,
                   shape=report.shape(rows_all))
    report.write_json(os.path.join(out, "summary.json"), summary)
    return mds


def run(args) -> dict:
    """Run the experiment of ``args`` (see `parse_args`); returns the summary dict.

    Every input is validated and ``--out`` created first (`prepare`); the tables and
    ``summary.json`` are rewritten after every controller (``complete`` false until the end),
    so an interrupted run keeps the controllers it finished.

    Raises:
      InputError: on bad input, before any work.
    """
    from dynamics.runtime import configure

    configure(threads=1)  # single closed loops: one intra-op thread (unless NPROC is set)
    t_start = time.time()
    settings = prepare(args)
    import jax
    import jax.numpy as jnp
    import numpy as np
    from tqdm.auto import tqdm

    from sweeps import protocol as proto
    from sweeps import report
    from sweeps.closed_loop import Reference, make_closed_loop
    from sweeps.experiment import experiment
    from sweeps.settings import init_lwpr
    from sweeps.trajectory import tool_position

    exp = experiment(settings)
    robot, model, refs, t_cycle = exp.robot, exp.model, exp.refs, exp.t_cycle
    slow, fast, slow_path = exp.traj["slow"], exp.traj["fast"], exp.paths["slow"]
    norm_in, norm_out, gains = exp.norm_in, exp.norm_out, exp.gains
    params = exp.loop_params()
    dt = 1.0 / 400.0
    kind = "smoke" if args.smoke else "quick" if args.quick else "full"
    protocols = proto.PROTOCOLS[kind]
    (s1, f1), (s2, f2) = (p.n_cycles() for p in protocols)
    chunk = fast.q.shape[0]
    names = controller_names(args.controllers)
    cfgs = _loop_configs(names, args.plant)

    total = 2 + sum(max(s1, s2) + f1 + f2 for c in cfgs if c.controller == "lwpr")
    bar = tqdm(total=total, unit="cycle", disable=args.no_progress, file=sys.stdout)
    results = {p.name: {} for p in protocols}
    rfs, t_switch, qlogs, timing, room = {}, {}, {}, {}, {}

    def summary(complete: bool) -> dict:
        return dict(
            protocol=kind, plant=args.plant, friction=settings.friction,
            settings=settings.to_dict(), complete=complete,
            controllers=[c.name for c in cfgs], done=list(timing),
            protocols={p.name: dict(slow_train_s=p.slow_train_s, fast_train_s=p.fast_train_s,
                                    eval_cycles=p.eval_cycles()) for p in protocols},
            gains=dict(kp=np.asarray(gains.kp).tolist(), kd=np.asarray(gains.kd).tolist()),
            norm_in=norm_in.tolist(), norm_out=norm_out.tolist(),
            timing=timing, total_wall_s=time.time() - t_start,
            rms={p.name: {k: {t: np.asarray(v).tolist() for t, v in r.items()}
                          for k, r in results[p.name].items()} for p in protocols},
            final_rfs={k: np.asarray(v[-1]).tolist() for k, v in rfs.items()},
            room=room,
            machine=dict(python=platform.python_version(), jax=jax.__version__,
                         cpus=os.cpu_count(), backend=jax.default_backend()),
        )

    for cfg in cfgs:
        name = cfg.name
        bar.set_description(name)
        loop = make_closed_loop(robot, cfg)
        lw = init_lwpr(settings, norm_in, norm_out) if cfg.controller == "lwpr" else None
        state0 = loop.init(slow.q[0], jnp.zeros(6), lw)
        t0 = time.time()
        compiled = loop.run.lower(model, params, state0, Reference(*(a[:chunk] for a in refs["slow"])))
        compiled.compile()
        t_compile = time.time() - t0
        t0 = time.time()
        if cfg.controller == "ct":
            _, rs = proto.run_stage(loop, model, params, state0, refs["slow"], 1, keep=(0,),
                                    chunk=chunk, progress=bar)
            st = loop.init(fast.q[0], jnp.zeros(6), None)
            _, rf = proto.run_stage(loop, model, params, st, refs["fast"], 1, chunk=chunk,
                                    progress=bar)
            for p in protocols:
                results[p.name][name] = {"slow": rs.rms, "fast": rf.rms}
            qlogs[name] = rs.q_logs[0]
            sim = t_cycle["slow"] + t_cycle["fast"]
        else:
            keep = (0, s1 - 1)
            state, ra = proto.run_stage(loop, model, params, state0, refs["slow"], s1, keep=keep,
                                        chunk=chunk, progress=bar)
            branch = state
            if s2 > s1:
                state, rb = proto.run_stage(loop, model, params, state, refs["slow"], s2 - s1,
                                            chunk=chunk, progress=bar)
                slow_rms = np.concatenate([ra.rms, rb.rms])
                slow_rfs = np.concatenate([ra.n_rfs, rb.n_rfs])
            else:
                slow_rms, slow_rfs = ra.rms, ra.n_rfs
            end_a, fa = proto.run_stage(loop, model, params, branch, refs["fast"], f1,
                                        chunk=chunk, progress=bar)
            end_b, fb = proto.run_stage(loop, model, params, state, refs["fast"], f2,
                                        chunk=chunk, progress=bar)
            ends = (end_a.lwpr, end_b.lwpr)
            room[name] = dict(
                refused=np.maximum(*(np.asarray(e.n_refused) for e in ends)).tolist(),
                capacity=max(e.config.capacity for e in ends),
                capacity_limit=ends[0].config.capacity_limit,
            )
            results[protocols[0].name][name] = {"slow": ra.rms, "fast": fa.rms}
            results[protocols[1].name][name] = {"slow": slow_rms[:s2], "fast": fb.rms}
            rfs[name] = np.concatenate([slow_rfs, fb.n_rfs])
            t_switch[name] = s2 * t_cycle["slow"]
            qlogs[name + ":initial"] = ra.q_logs[0]
            qlogs[name + ":trained"] = ra.q_logs[s1 - 1]
            sim = max(s1, s2) * t_cycle["slow"] + (f1 + f2) * t_cycle["fast"]
        wall = time.time() - t0
        timing[name] = dict(compile_s=t_compile, run_s=wall, sim_s=sim, realtime=sim / wall)
        write_outputs(args.out, protocols, results, summary(complete=False))
    bar.close()

    if not args.no_figures:
        curves = {}
        main = "lwpr-full"
        if "ct" in qlogs:
            curves["CT"] = np.asarray(tool_position(robot, qlogs["ct"]))
        if main + ":initial" in qlogs:
            curves["LWPR full prior, initial"] = np.asarray(tool_position(robot, qlogs[main + ":initial"]))
            curves[f"LWPR full prior, {protocols[0].slow_train_s:g} s"] = np.asarray(
                tool_position(robot, qlogs[main + ":trained"]))
        report.fig_asterisk(os.path.join(args.out, "fig2_asterisk.png"), slow_path.p, curves,
                            "Fig. 2: slow asterisk, task space")
        for p in protocols:
            lw_curves = {k: v for k, v in results[p.name].items() if k != "ct"}
            report.fig_learning_curves(os.path.join(args.out, f"learning_curves_{p.name}.png"),
                                       lw_curves, t_cycle, results[p.name].get("ct"),
                                       f"Learning curves ({p.name} protocol)")
        if rfs:
            report.fig_rfs(os.path.join(args.out, "rfs.png"), rfs, 40 * dt, t_switch,
                           "RFs over time (slow, then fast at the dotted line)")
    final = summary(complete=True)
    mds = write_outputs(args.out, protocols, results, final)
    return dict(final, markdown=mds)


def print_summary(summary: dict) -> None:
    """The tables, the key ratios, the shape of the paper (`sweeps.report.shape`) and the
    runtimes."""
    from sweeps.report import shape_lines

    s = summary.get("settings")
    if s:
        print(f"friction {s['friction']}, omega {s['omega']:g} rad/s, zeta {s['zeta']:g}, "
              f"{summary.get('protocol')} protocol, {summary.get('plant')} plant")
    for md in summary["markdown"]:
        print(md)
    for tname, rows in summary["tables"].items():
        ct = next((r["avg"] for r in rows if r["row"] == "CT Controller (slow)"), None)
        for r in rows:
            if ct and r["controller"] != "ct" and r["trajectory"] == "slow" and r["cycle"] > 0:
                print(f"{tname}: {r['controller']:<22} {r['row']}: {r['avg']:.3f} deg, "
                      f"{r['avg'] / ct:.2f} of CT ({ct:.3f} deg)")
    print("Shape of the paper (sweeps.report.shape):")
    for line in shape_lines(summary.get("shape", {})):
        print("  " + line)
    for name, t in summary["timing"].items():
        print(f"{name:<22} compile {t['compile_s']:6.1f} s  run {t['run_s']:7.1f} s  "
              f"{t['sim_s']:7.1f} sim-s  {t['realtime']:5.2f}x real time")
    print(f"total {summary['total_wall_s']:.0f} s")
    for name, r in summary.get("room", {}).items():
        if any(r["refused"]):
            print(f"REFUSED: {name} refused {sum(r['refused'])} RFs for lack of room "
                  f"(per joint {r['refused']}, capacity limit {r['capacity_limit']}): its "
                  "errors are bound by the capacity, not by the method")
    for name, reason in summary["diverged"].items():
        print(f"DIVERGED: {name}: {reason} (limit {summary['diverge_at_deg']:g} deg)")


def main(argv=None) -> int:
    """Console entry point (``jlwpr-paper``): 0 on success, 1 if a controller diverged, 2 on
    bad input (before any work), 130 if interrupted (the finished controllers are kept)."""
    from sweeps.settings import InputError

    args = parse_args(argv)
    try:
        summary = run(args)
    except InputError as err:
        print(f"python -m sweeps.paper: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted; the controllers finished so far are in {os.path.abspath(args.out)}/ "
              "(summary.json: complete false)", file=sys.stderr)
        return 130
    print_summary(summary)
    print(f"results in {os.path.abspath(args.out)}/")
    return exit_status(summary)


def exit_status(summary: dict) -> int:
    """1 (with a message on stderr) if a controller diverged, else 0."""
    if summary["diverged"]:
        print(f"python -m sweeps.paper: {len(summary['diverged'])} controller(s) diverged: "
              f"{', '.join(summary['diverged'])}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
