"""Reproduce the paper's Tables 1 and 2 and Fig. 2: ``python -m sweeps.paper [--protocol full]``.

Runs CT and the LWPR controllers (``--controllers``, default: full, gravity and no prior; the full
prior in the residual mode) on the slow then the fast asterisk for the training times of
``--protocol`` (quick by default; full: the paper's), learning online at 400 Hz, and writes to
``--out``:
``table1.md/.csv/.json``, ``table2.*``, ``fig2_asterisk.png``, ``learning_curves_table{1,2}.png``,
``rfs.png``, ``summary.json`` (settings, runtimes, all per-cycle RMS curves, and ``shape``: for
each claim of the paper whether it holds, ours and the paper's numbers, `sweeps.report.shape`).
``--friction`` chooses the reading of the paper's friction (eq. 9), ``--sample`` that of the
learning sample's acceleration (observed or desired, docs/experiment.md §5; both in
`sweeps.settings`, named in ``summary.json`` and in every table's caption).

Each learner runs the slow trajectory for the longer of the two tables' slow stages; the state
after Table 1's slow stage is branched off for Table 1's fast stage, the slow run then continues
to Table 2's slow stage and its fast stage (the same numbers as two separate runs, less work).
The controllers run side by side, one per thread and host device (``--jobs``, default the CPU
count; `jobs`): each closed loop is a jitted computation on one XLA thread, so on C cores C of
them run at once.

Every input is validated and ``--out`` created before any work (bad input: exit status 2).
The folder then describes the run in progress: the files an earlier run wrote there are removed
(`output_names`; no other file) and ``summary.json`` says ``complete: false`` for this run; the
tables and ``summary.json`` are rewritten after every controller; a controller whose RMS error
is non-finite or above `sweeps.protocol.DIVERGE_DEG` (30 deg) is flagged there and the exit
status is 1. Ctrl-C cancels the queued controllers and ends the process at once with status 130,
the finished controllers kept (`run`, `main`); a second Ctrl-C ends it at once too.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import dataclasses
import os
import platform
import queue
import signal
import sys
import threading
import time
from typing import Any, NamedTuple

from sweeps import cli


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m sweeps.paper", description=__doc__.split("\n")[0])
    cli.add_protocol(p, "training times: quick (slow 21.6/32.4 s, fast 4.32/6.48 s; the "
                        "default), full (the paper's 90/150 s and 45/60 s), smoke (tests: one "
                        "slow and one fast training cycle)")
    cli.add_controllers(p, "full,gravity,none,full-residual",
                        "comma-separated LWPR controllers, CT always runs: prior kinds (full, "
                        "rbd, gravity, none), suffix -residual for the residual mode")
    cli.add_plant_and_friction(p)
    cli.add_sample(p)
    p.add_argument("--out", default="results", help="results folder (default: results/)")
    p.add_argument("--config", default=None, help="JSON file of settings (sweeps.settings)")
    p.add_argument("--jobs", type=int, default=None,
                   help="controllers run at once, each on its own thread and host device (default: the "
                        "CPU count)")
    p.add_argument("--no-figures", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def prepare(args):
    """Validate every input and create ``--out``, before any work; returns the `Settings`.

    Raises:
      InputError: on a bad setting, controller name or results folder.
    """
    from sweeps.settings import InputError

    settings = cli.settings(args)
    cli.controller_names(args.controllers)
    if args.jobs is not None and args.jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {args.jobs}")
    cli.check_out(args.out)
    return settings


def figure_names(protocols) -> list[str]:
    """The figures of `write_figures`: Fig. 2, the learning curves per table, the RFs."""
    return ["fig2_asterisk.png", *(f"learning_curves_{p.name}.png" for p in protocols),
            "rfs.png"]


def output_names(protocols) -> list[str]:
    """Every file `run` writes in ``--out``: the tables, the figures and ``summary.json``."""
    from sweeps.report import TABLE_FORMATS

    return [*(f"{p.name}.{ext}" for p in protocols for ext in TABLE_FORMATS),
            *figure_names(protocols), "summary.json"]


def start_outputs(out: str, protocols, summary: dict) -> None:
    """Make ``out`` describe the run that starts: remove the files an earlier run wrote there
    (`output_names`; no other file), then write this run's ``summary`` (``complete`` false,
    nothing done) as ``summary.json``.

    Raises:
      InputError: if one of them cannot be removed (e.g. a folder of that name).
    """
    from sweeps import report
    from sweeps.settings import InputError

    for name in output_names(protocols):
        path = os.path.join(out, name)
        try:
            os.remove(path)
        except FileNotFoundError:
            pass
        except OSError as err:
            raise InputError(f"cannot remove {path}, an earlier run's: "
                             f"{err.strerror or err}") from None
    report.write_json(os.path.join(out, "summary.json"), dict(summary, tables={}, diverged={}))


def loop_configs(names, plant: str, sample: str = "observed") -> list:
    """CT, then the LWPR controllers ``names`` (`sweeps.cli.controller_names`) on ``plant``
    learning from samples of the reading ``sample`` (`Settings.sample`), as
    `sweeps.closed_loop.LoopConfig`. Their names do not depend on ``sample``."""
    from sweeps.closed_loop import LoopConfig

    cfgs = [LoopConfig(controller="ct", plant=plant, sample=sample)]
    for n in names:
        prior, mode = cli.split_controller(n)
        cfgs.append(LoopConfig(controller="lwpr", prior=prior, mode=mode, plant=plant,
                               sample=sample))
    return cfgs


TITLES = {"table1": "Table 1: full prior", "table2": "Table 2: gravity-only prior"}


def table_title(table: str, sample: str = "observed") -> str:
    """A table's caption: the paper's title and the learning sample's reading
    (`sweeps.settings.SAMPLE_CAPTIONS`)."""
    from sweeps.settings import SAMPLE_CAPTIONS

    return f"{TITLES[table]}; {SAMPLE_CAPTIONS[sample]}"


def write_outputs(out: str, protocols, results: dict, summary: dict) -> list[str]:
    """The tables and ``summary.json`` of the controllers run so far (atomic writes); returns the
    Markdown tables. ``summary`` gets ``tables`` and ``diverged`` (controller -> reason)."""
    from sweeps import report
    from sweeps.protocol import DIVERGE_DEG

    sample = summary.get("sample", "observed")
    mds, rows_all, diverged = [], {}, {}
    for p in protocols:
        rows = report.table_rows(p.name, results[p.name], p)
        rows_all[p.name] = rows
        mds.append(report.write_table(out, p.name, rows, table_title(p.name, sample)))
        for r in rows:
            if r["status"] != "ok":
                diverged.setdefault(r["controller"], f"{p.name}: {r['reason']}")
    shape = report.shape(rows_all)
    summary.update(tables=rows_all, diverged=diverged, diverge_at_deg=DIVERGE_DEG,
                   shape=shape, shape_counts=report.shape_counts(shape))
    report.write_json(os.path.join(out, "summary.json"), summary)
    return mds


@dataclasses.dataclass
class Collected:
    """What the controllers run so far produced; the summary and the figures read it."""

    results: dict  #: table -> controller -> {"slow", "fast"}: (cycles, n) RMS (deg).
    rfs: dict = dataclasses.field(default_factory=dict)  #: learner -> (samples, n) RFs.
    t_switch: dict = dataclasses.field(default_factory=dict)  #: learner -> time of fast (s).
    qlogs: dict = dataclasses.field(default_factory=dict)  #: label -> (T, n) joint positions.
    timing: dict = dataclasses.field(default_factory=dict)  #: controller -> times (s).
    room: dict = dataclasses.field(default_factory=dict)  #: learner -> refused RFs, capacity.

    def merge(self, other: Collected, order) -> None:
        """Add one controller's results; each table's controllers stay in ``order``."""
        for t, r in other.results.items():
            merged = {**self.results[t], **r}
            self.results[t] = {k: merged[k] for k in order if k in merged}
        for name in ("rfs", "t_switch", "qlogs", "timing", "room"):
            getattr(self, name).update(getattr(other, name))


class Stages(NamedTuple):
    """One controller's closed loop and what its stages share (`sweeps.protocol.run_stage`)."""

    loop: Any
    exp: Any
    params: Any
    chunk: int  #: control steps per jitted call: one fast cycle, a fifth of a slow one.
    bar: Any
    name: str  #: the controller's, for the progress bar.
    stop: Any = None  #: a `threading.Event`: set, the stage stops before its next chunk.

    def run(self, state, stage: str, n_cycles: int, **kw):
        from sweeps import protocol as proto

        return proto.run_stage(self.loop, self.exp.model, self.params, state,
                               self.exp.refs[stage], n_cycles, chunk=self.chunk,
                               progress=self.bar, label=self.name, stop=self.stop, **kw)


class Interrupted(KeyboardInterrupt):
    """Ctrl-C (or a `KeyboardInterrupt` of a controller) while `run` ran the controllers: the
    queued ones were cancelled, the running ones stop before their next chunk."""

    def __init__(self, running: int):
        super().__init__(f"{running} controller(s) still running")
        self.running = running  #: controllers still compiling or in a chunk, not cancellable.


def end_process(status: int) -> None:
    """End the process at once with exit ``status``, without waiting for the controllers still
    running: XLA cannot cancel a compilation or a chunk, so Python would wait for them at exit
    (over a minute), and a Ctrl-C during that wait aborted the process in XLA's threads.
    Standard output and error are flushed first; no file of ``--out`` is being written (`run`).
    """
    for f in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            f.flush()
    os._exit(status)


@contextlib.contextmanager
def ctrl_c(stop: threading.Event, lock):
    """While `run` runs in the main thread, with Python's own SIGINT handler in place: the
    first Ctrl-C sets ``stop`` (the controllers stop before their next chunk) and raises
    `KeyboardInterrupt` as Python's handler would; a second one ends the process at once with
    status 130 (`end_process`), after the write in flight if any (``lock``, at most 5 s)."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield  # another thread, or SIGINT ignored or handled by the caller: leave it
        return

    def handler(signum, frame):
        if stop.is_set():
            lock.acquire(timeout=5)
            print("python -m sweeps.paper: interrupted again, exiting", file=sys.stderr)
            end_process(130)
        stop.set()
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def run(args) -> dict:
    """Run the experiment of ``args`` (see `parse_args`); returns the summary dict.

    Every input is validated and ``--out`` created first (`prepare`); then the folder describes
    this run (`start_outputs`: ``summary.json`` with ``complete`` false, the earlier run's
    tables and figures removed); the tables and ``summary.json`` are rewritten after every
    controller, so an interrupted run keeps the controllers it finished.

    The controllers run on ``--jobs`` threads (`jobs`). On Ctrl-C (`ctrl_c`) or an error in a
    controller, the queued controllers are cancelled (never compiled), the running ones stop
    before their next chunk and write nothing more, and the files on disk are whole when it
    raises: `Interrupted` says how many are still running (compiling, or in a chunk), which
    the caller may leave behind (`main` ends the process, `end_process`).

    Raises:
      InputError: on bad input, before any work.
      Interrupted: on Ctrl-C while the controllers run; KeyboardInterrupt before.
    """
    from dynamics import runtime

    n_jobs = jobs(args.jobs, 1 + len(cli.controller_names(args.controllers)))
    runtime.host_devices(n_jobs)  # one CPU device per controller running at once
    # single closed loops: one intra-op thread (unless NPROC is set); compiled loops kept on disk
    runtime.configure(threads=1, compilation_cache=runtime.compilation_cache_dir())
    t_start = time.time()
    settings = prepare(args)
    from sweeps.protocol import PROTOCOLS

    protocols = PROTOCOLS[args.protocol]
    cfgs = loop_configs(cli.controller_names(args.controllers), args.plant, settings.sample)
    got = Collected(results={p.name: {} for p in protocols})
    start_outputs(args.out, protocols,
                  summary_of(args, settings, cfgs, protocols, got, t_start, complete=False))
    # lock: the controllers' writes; re-entrant, since a second Ctrl-C's handler takes it in the
    # main thread, which may hold it already
    lock, stop = threading.RLock(), threading.Event()
    with ctrl_c(stop, lock):
        exp = run_controllers(args, settings, protocols, cfgs, got, n_jobs, t_start, lock, stop)
        if not args.no_figures:
            write_figures(args.out, exp, protocols, got)
        final = summary_of(args, settings, cfgs, protocols, got, t_start, complete=True, exp=exp)
        return dict(final, markdown=write_outputs(args.out, protocols, got.results, final))


def run_controllers(args, settings, protocols, cfgs, got: Collected, n_jobs: int,
                    t_start: float, lock, stop: threading.Event):
    """Build the experiment and run the controllers ``cfgs``, ``n_jobs`` at a time, each on
    its own thread and device, into ``got``, writing the tables and ``summary.json`` after
    each (under ``lock``, unless ``stop`` is set); returns the experiment.

    Raises:
      Interrupted: on a `KeyboardInterrupt` once the controllers run (`run`).
    """
    import jax
    from tqdm.auto import tqdm

    from sweeps.experiment import experiment

    exp = experiment(settings)
    order = [c.name for c in cfgs]
    bar = tqdm(total=total_cycles(cfgs, protocols), unit="cycle", disable=args.no_progress,
               file=sys.stdout, desc=f"{len(cfgs)} controllers, {n_jobs} at a time")
    free = queue.SimpleQueue()  # a controller runs on a device no other running one holds
    devices = jax.devices()
    for i in range(n_jobs):
        free.put(devices[i % len(devices)])

    def one(cfg) -> None:
        device = free.get()
        try:
            if stop.is_set():  # started as the others were cancelled
                return
            with jax.default_device(device):
                done = run_controller(exp, cfg, protocols, bar, stop)
        finally:
            free.put(device)
        with lock:
            if stop.is_set():  # interrupted: the files stay as they are
                return
            got.merge(done, order)
            write_outputs(args.out, protocols, got.results, summary_of(
                args, settings, cfgs, protocols, got, t_start, complete=False, exp=exp))

    pool = concurrent.futures.ThreadPoolExecutor(n_jobs, thread_name_prefix="sweeps.paper")
    futures = []
    try:
        for c in cfgs:
            futures.append(pool.submit(one, c))
        for f in futures:
            f.result()
    except BaseException as err:
        stop.set()  # the running controllers stop before their next chunk, and write nothing
        with lock:  # ... once the write in flight, if any, is done
            pass
        pool.shutdown(wait=False, cancel_futures=True)  # the queued ones never start
        if isinstance(err, KeyboardInterrupt):
            raise Interrupted(sum(not f.done() for f in futures)) from None
        raise
    finally:
        bar.close()
    pool.shutdown()
    return exp


def jobs(requested: int | None, n_controllers: int) -> int:
    """Controllers run at once: ``requested``, or the CPU count, at most ``n_controllers``.

    Each runs in its own thread, on its own device, with one XLA intra-op thread
    (`dynamics.runtime.configure`): on a CPU `run` splits the backend into that many host
    devices (`dynamics.runtime.host_devices`), since XLA runs the computations of one CPU
    device one at a time (two threads on one device took as long as one after the other), so
    on C cores C closed loops run side by side."""
    return max(1, min(requested or os.cpu_count() or 1, n_controllers))


def total_cycles(cfgs, protocols) -> int:
    """Cycles the run simulates: one slow and one fast for CT, the longer slow stage of the two
    tables and both fast stages for each learner (module docstring)."""
    (s1, f1), (s2, f2) = (p.n_cycles() for p in protocols)
    return 2 + sum(max(s1, s2) + f1 + f2 for c in cfgs if c.controller == "lwpr")


def run_controller(exp, cfg, protocols, bar, stop=None) -> Collected:
    """Compile and run one controller (`run_ct` or `run_learner`); returns its results."""
    import jax.numpy as jnp

    from sweeps.closed_loop import Reference, make_closed_loop
    from sweeps.settings import init_lwpr

    loop = make_closed_loop(exp.robot, cfg)
    lw = init_lwpr(exp.settings, exp.norm_in, exp.norm_out) if cfg.controller == "lwpr" else None
    state0 = loop.init(exp.traj["slow"].q[0], jnp.zeros(exp.robot.n), lw)
    stages = Stages(loop, exp, exp.loop_params(), exp.traj["fast"].q.shape[0], bar, cfg.name,
                    stop)
    t0 = time.time()
    first = Reference(*(a[: stages.chunk] for a in exp.refs["slow"]))
    loop.run.lower(exp.model, stages.params, state0, first).compile()
    t_compile = time.time() - t0
    t0 = time.time()
    got = Collected(results={p.name: {} for p in protocols})
    sim = (run_ct if cfg.controller == "ct" else run_learner)(stages, state0, cfg.name,
                                                              protocols, got)
    wall = time.time() - t0
    got.timing[cfg.name] = dict(compile_s=t_compile, run_s=wall, sim_s=sim, realtime=sim / wall)
    return got


def run_ct(stages: Stages, state0, name: str, protocols, got: Collected) -> float:
    """CT: one slow and one fast cycle, each from rest on its reference (no learning: its
    cycles are alike; docs/experiment.md §6); returns the simulated time (s)."""
    import jax.numpy as jnp

    exp = stages.exp
    _, rs = stages.run(state0, "slow", 1, keep=(0,))
    _, rf = stages.run(stages.loop.init(exp.traj["fast"].q[0], jnp.zeros(exp.robot.n), None),
                       "fast", 1)
    for p in protocols:
        got.results[p.name][name] = {"slow": rs.rms, "fast": rf.rms}
    got.qlogs[name] = rs.q_logs[0]
    return exp.t_cycle["slow"] + exp.t_cycle["fast"]


def run_learner(stages: Stages, state0, name: str, protocols, got: Collected) -> float:
    """A learner through both tables' protocols in one slow run (module docstring): slow for
    Table 1's cycles, branched to Table 1's fast stage, slow on to Table 2's cycles, then
    Table 2's fast stage; returns the simulated time (s)."""
    import numpy as np

    (s1, f1), (s2, f2) = (p.n_cycles() for p in protocols)
    exp = stages.exp
    state, ra = stages.run(state0, "slow", s1, keep=(0, s1 - 1))
    branch = state
    slow_rms, slow_rfs = ra.rms, ra.n_rfs
    if s2 > s1:
        state, rb = stages.run(state, "slow", s2 - s1)
        slow_rms = np.concatenate([ra.rms, rb.rms])
        slow_rfs = np.concatenate([ra.n_rfs, rb.n_rfs])
    end_a, fa = stages.run(branch, "fast", f1)
    end_b, fb = stages.run(state, "fast", f2)
    ends = (end_a.lwpr, end_b.lwpr)
    got.room[name] = dict(
        refused=np.maximum(*(np.asarray(e.n_refused) for e in ends)).tolist(),
        capacity=max(e.config.capacity for e in ends),
        capacity_limit=ends[0].config.capacity_limit,
    )
    got.results[protocols[0].name][name] = {"slow": ra.rms, "fast": fa.rms}
    got.results[protocols[1].name][name] = {"slow": slow_rms[:s2], "fast": fb.rms}
    got.rfs[name] = np.concatenate([slow_rfs, fb.n_rfs])
    got.t_switch[name] = s2 * exp.t_cycle["slow"]
    got.qlogs[name + ":initial"] = ra.q_logs[0]
    got.qlogs[name + ":trained"] = ra.q_logs[s1 - 1]
    return max(s1, s2) * exp.t_cycle["slow"] + (f1 + f2) * exp.t_cycle["fast"]


def summary_of(args, settings, cfgs, protocols, got: Collected, t_start: float,
               complete: bool, exp=None) -> dict:
    """``summary.json`` of the controllers run so far (`write_outputs` adds the tables); the
    gains and normalisation once the experiment ``exp`` is built."""
    import jax
    import numpy as np

    built = {} if exp is None else dict(
        gains=dict(kp=np.asarray(exp.gains.kp).tolist(), kd=np.asarray(exp.gains.kd).tolist()),
        norm_in=np.asarray(exp.norm_in).tolist(), norm_out=np.asarray(exp.norm_out).tolist())
    return dict(
        protocol=args.protocol, plant=args.plant, friction=settings.friction,
        sample=settings.sample,
        settings=settings.to_dict(), complete=complete,
        controllers=[c.name for c in cfgs], done=list(got.timing),
        protocols={p.name: dict(slow_train_s=p.slow_train_s, fast_train_s=p.fast_train_s,
                                eval_cycles=p.eval_cycles()) for p in protocols},
        **built,
        timing=got.timing, total_wall_s=time.time() - t_start,
        rms={p.name: {k: {t: np.asarray(v).tolist() for t, v in r.items()}
                      for k, r in got.results[p.name].items()} for p in protocols},
        final_rfs={k: np.asarray(v[-1]).tolist() for k, v in got.rfs.items()},
        room=got.room,
        machine=dict(python=platform.python_version(), jax=jax.__version__,
                     cpus=os.cpu_count(), backend=jax.default_backend()),
    )


def write_figures(out: str, exp, protocols, got: Collected) -> None:
    """Fig. 2 (the slow asterisk in task space: CT and the full-prior learner before and after
    Table 1's slow training), the learning curves per table and the RFs over time."""
    import numpy as np

    from sweeps import report
    from sweeps.closed_loop import DT_CONTROL
    from sweeps.protocol import RF_EVERY
    from sweeps.trajectory import tool_position

    def tool(label):
        return np.asarray(tool_position(exp.robot, got.qlogs[label]))

    asterisk, *learning_curves, rfs = (os.path.join(out, n) for n in figure_names(protocols))
    curves, main = {}, "lwpr-full"
    if "ct" in got.qlogs:
        curves["CT"] = tool("ct")
    if main + ":initial" in got.qlogs:
        curves["LWPR full prior, initial"] = tool(main + ":initial")
        curves[f"LWPR full prior, {protocols[0].slow_train_s:g} s"] = tool(main + ":trained")
    report.fig_asterisk(asterisk, exp.paths["slow"].p, curves,
                        "Fig. 2: slow asterisk, task space")
    for p, path in zip(protocols, learning_curves, strict=True):
        lw_curves = {k: v for k, v in got.results[p.name].items() if k != "ct"}
        report.fig_learning_curves(path, lw_curves, exp.t_cycle, got.results[p.name].get("ct"),
                                   f"Learning curves ({p.name} protocol)")
    if got.rfs:
        report.fig_rfs(rfs, got.rfs, RF_EVERY * DT_CONTROL, got.t_switch,
                       "RFs over time (slow, then fast at the dotted line)")


def print_summary(summary: dict) -> None:
    """The tables, the key ratios, the shape of the paper (`sweeps.report.shape`) and the
    runtimes."""
    from sweeps.report import shape_count_line, shape_lines

    s = summary.get("settings")
    if s:
        print(f"friction {s['friction']}, omega {s['omega']:g} rad/s, zeta {s['zeta']:g}, "
              f"{summary.get('protocol')} protocol, {summary.get('plant')} plant, "
              f"{s.get('sample', 'observed')} learning sample")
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
    print("  " + shape_count_line(summary.get("shape", {})))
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
    bad input (before any work), 130 if interrupted (the finished controllers are kept).

    Interrupted while controllers are still compiling or in a chunk (`Interrupted`), it ends
    the process at once with 130 (`end_process`) rather than return and wait for them at exit.
    """
    from sweeps.settings import InputError

    args = parse_args(argv)
    try:
        summary = run(args)
    except InputError as err:
        print(f"python -m sweeps.paper: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as err:
        print(f"interrupted; the controllers finished so far are in {os.path.abspath(args.out)}/ "
              "(summary.json: complete false)", file=sys.stderr)
        if getattr(err, "running", 0):
            end_process(130)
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
