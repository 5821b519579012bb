"""Hyperparameter sweeps as one compiled, vmapped and sharded program (`python -m sweeps.grid`).

A sweep runs a list of configurations, each a dict of hyperparameters:

- traced (vmapped, one compilation for all their values): ``w_gen``, ``init_D`` (a scalar or
  three per-block values for (q, qd, qdd), in the normalised units of `sweeps.settings`),
  ``init_alpha`` (the distance-metric learning rate), ``penalty``, ``kappa`` (the prior's
  strength in pseudo-samples);
- static (one compilation per value): ``prior``, the prior kind of `dynamics.make_prior`.

Each configuration's values are validated by `jlwpr.make_params` before anything is traced;
the others come from the base `Settings`. Two tasks share this interface:

- ``loop``: the closed loop of the paper's protocol (`sweeps.protocol`), the slow asterisk for
  ``n_slow`` cycles then the fast one for ``n_fast`` cycles, learning throughout (or one stage
  alone, from a fresh learner). Error: RMS joint error per cycle (deg).
- ``stream``: the learner alone on a recorded stream, the samples ((q, qd, qdd_obs), u) of a CT
  run of the same protocol: per sample an a-priori prediction (creating prior RFs, paper Fig. 1)
  then an update. Error: nMSE of the a-priori torque prediction per cycle (the squared error's
  mean over the cycle divided by the variance of the stage's torques, per joint).

Per stage, "initial" is the first cycle's error and "trained" the last one's; the score of a
configuration is the mean over stages of the trained error averaged over the joints. A
configuration whose error is non-finite or above ``diverge_at`` is flagged (``status``
``diverged`` and a ``reason``); lanes of a vmap are independent, so it does not affect the
others.

Execution: configurations are grouped by prior kind; each group runs in chunks of a fixed size
(the last one padded), every chunk one call of the same compiled ``jit(vmap(run_one))`` whose
configuration axis is split over all `jax.devices()` by a 1-D mesh (`NamedSharding`), so one
command uses every device of a machine (and of all processes after `jax.distributed`). Rows are
appended to ``sweep.jsonl`` after every chunk, each with the digest of the task and the base
settings; a rerun skips the configurations already there and refuses rows of another digest.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import itertools
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import jlwpr
from dynamics.priors import PRIOR_KINDS, make_prior
from sweeps.closed_loop import LoopConfig, LoopParams, Reference, make_closed_loop
from sweeps.control import learner_input
from sweeps.experiment import STAGES, Experiment
from sweeps.protocol import DIVERGE_DEG, PROTOCOLS, divergence, run_cycles
from sweeps.settings import InputError, Settings, init_lwpr, lwpr_params

TASKS = ("loop", "stream")
TRACED = ("w_gen", "init_D", "init_alpha", "penalty", "kappa")
AXES = TRACED + ("prior",)
UNITS = {"loop": "deg", "stream": "nMSE"}


# ----------------------------------------------------------------------------- configurations


def default_config(settings: Settings, prior: str = "full") -> dict[str, Any]:
    """The configuration of the base settings (the row the best one is compared with)."""
    lw, ref = settings.lwpr, jlwpr.make_params(1)  # ref: the reference's defaults
    return normalise_config(
        dict(
            w_gen=lw.get("w_gen", ref.w_gen),
            init_D=lw.get("init_D", ref.init_D[0]),
            init_alpha=lw.get("init_alpha", ref.init_alpha[0]),
            penalty=lw.get("penalty", ref.penalty),
            kappa=settings.kappa,
            prior=prior,
        )
    )


def normalise_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """Canonical form: floats, ``init_D`` a float or a 3-tuple of floats, known keys only."""
    unknown = set(cfg) - set(AXES)
    if unknown:
        raise ValueError(f"unknown sweep axes {sorted(unknown)}; known: {AXES}")
    out = {k: float(np.asarray(cfg[k])) for k in TRACED if k not in ("init_D",) and k in cfg}
    if "init_D" in cfg:
        d = np.asarray(cfg["init_D"], dtype=np.float64)
        if d.ndim == 0:
            out["init_D"] = float(d)
        elif d.shape == (3,):
            out["init_D"] = tuple(float(v) for v in d)
        else:
            raise ValueError(f"a swept init_D is a scalar or 3 block values, got shape {d.shape}")
    if "prior" in cfg:
        if cfg["prior"] not in PRIOR_KINDS:
            raise ValueError(f"prior must be one of {PRIOR_KINDS}, got {cfg['prior']!r}")
        out["prior"] = str(cfg["prior"])
    return {k: out[k] for k in AXES if k in out}


def grid(**axes: Sequence[Any]) -> list[dict[str, Any]]:
    """The Cartesian product of the given axes (names of `AXES`), in order."""
    names = [k for k in AXES if k in axes]
    if set(axes) - set(names):
        raise ValueError(f"unknown sweep axes {sorted(set(axes) - set(names))}; known: {AXES}")
    values = [list(axes[k]) for k in names]
    if any(len(v) == 0 for v in values):
        raise ValueError("every sweep axis needs at least one value")
    return [normalise_config(dict(zip(names, combo, strict=True)))
            for combo in itertools.product(*values)]


#: Log-uniform ranges of `random_search` [ours]; init_D is drawn per block.
RANDOM_RANGES = dict(w_gen=(0.02, 0.5), init_D=(0.05, 200.0), init_alpha=(0.3, 300.0),
                     penalty=(1e-8, 1e-3), kappa=(0.1, 100.0))


def random_search(n: int, seed: int = 0, axes: Sequence[str] = ("w_gen", "init_D", "init_alpha"),
                  ranges: dict | None = None, priors: Sequence[str] = ("full",)
                  ) -> list[dict[str, Any]]:
    """``n`` configurations drawn log-uniformly from ``ranges`` (default `RANDOM_RANGES`)."""
    ranges = {**RANDOM_RANGES, **(ranges or {})}
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        c: dict[str, Any] = {}
        for k in axes:
            lo, hi = ranges[k]
            size = 3 if k == "init_D" else None
            c[k] = np.exp(rng.uniform(np.log(lo), np.log(hi), size=size))
        c["prior"] = priors[rng.integers(len(priors))]
        out.append(normalise_config(c))
    return out


def config_key(cfg: dict[str, Any]) -> str:
    """A stable text key of a (complete) configuration, for resuming."""
    return json.dumps(normalise_config(cfg), sort_keys=True)


def complete(cfg: dict[str, Any], base: dict[str, Any]) -> dict[str, Any]:
    """``cfg`` with the axes it does not set taken from ``base``."""
    return normalise_config({**base, **cfg})


def settings_for(base: Settings, cfg: dict[str, Any]) -> Settings:
    """The `Settings` of one configuration (the file ``sweeps.paper --config`` reads)."""
    lw = dict(base.lwpr)
    for k in ("w_gen", "init_D", "init_alpha", "penalty"):
        if k in cfg:
            lw[k] = list(cfg[k]) if isinstance(cfg[k], tuple) else cfg[k]
    kappa = cfg.get("kappa", base.kappa)
    return dataclasses.replace(base, lwpr=lw, kappa=float(kappa))


class Hyper(NamedTuple):
    """The traced hyperparameters of a batch of configurations (leading axis: configuration)."""

    lwpr: jlwpr.LWPRParams
    kappa: jax.Array


def pack(exp: Experiment, cfgs: Sequence[dict[str, Any]]) -> Hyper:
    """Validate and stack the configurations' hyperparameters (numpy leaves, axis 0).

    Raises:
      ValueError: on an invalid value (by `jlwpr.make_params`; kappa must be finite and > 0).
    """
    ps, ks = [], []
    for c in cfgs:
        s = settings_for(exp.settings, c)
        ps.append(lwpr_params(s, exp.norm_in, exp.norm_out))
        if not (math.isfinite(s.kappa) and s.kappa > 0):
            raise ValueError(f"kappa must be finite and > 0, got {s.kappa}")
        ks.append(s.kappa)
    lw = jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x) for x in a]), *ps)
    return Hyper(lwpr=lw, kappa=np.asarray(ks, dtype=np.asarray(ps[0].w_gen).dtype))


# ----------------------------------------------------------------------------- the task


@dataclasses.dataclass(frozen=True)
class Task:
    """What every configuration of a sweep runs (static; hashable).

    Attributes:
      kind: ``"loop"`` or ``"stream"`` (module docstring).
      stages: the stages run in order, a subset of ``("slow", "fast")``.
      n_cycles: cycles per stage, e.g. ``(("slow", 3), ("fast", 5))``.
      plant: ``"brax"`` or ``"native"``.
      mode: ``"taylor"`` or ``"residual"``.
      steps: if set, a "cycle" is only the first ``steps`` control steps (for tests).
      diverge_at: error above which a configuration is flagged (deg for loop, nMSE for stream).
    """

    kind: str = "loop"
    stages: tuple[str, ...] = STAGES
    n_cycles: tuple[tuple[str, int], ...] = (("slow", 3), ("fast", 5))
    plant: str = "brax"
    mode: str = "taylor"
    steps: int | None = None
    diverge_at: float | None = None

    def __post_init__(self):
        if self.kind not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {self.kind!r}")
        if not self.stages or any(s not in STAGES for s in self.stages):
            raise ValueError(f"stages must be a non-empty subset of {STAGES}, got {self.stages}")
        n = dict(self.n_cycles)
        if any(n.get(s, 0) < 1 for s in self.stages):
            raise ValueError(f"every stage needs >= 1 cycle, got {self.n_cycles}")
        if self.steps is not None and self.steps < 1:
            raise ValueError(f"steps must be >= 1, got {self.steps}")

    @property
    def limit(self) -> float:
        """The divergence threshold (default: 30 deg for loop, 10 for stream nMSE)."""
        if self.diverge_at is not None:
            return float(self.diverge_at)
        return DIVERGE_DEG if self.kind == "loop" else 10.0

    def cycles(self, stage: str) -> int:
        return dict(self.n_cycles)[stage]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["stages"], d["n_cycles"] = list(self.stages), dict(self.n_cycles)
        return d


def protocol_task(protocol: str = "quick", stage: str = "both", **kw) -> Task:
    """A `Task` with the cycle counts of Table 1 of a `sweeps.protocol` protocol.

    ``stage``: ``"both"`` (slow then fast, the paper's protocol), ``"slow"`` or ``"fast"``.
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {tuple(PROTOCOLS)}, got {protocol!r}")
    if stage not in ("both",) + STAGES:
        raise ValueError(f"stage must be 'both', 'slow' or 'fast', got {stage!r}")
    n_slow, n_fast = PROTOCOLS[protocol][0].n_cycles()
    stages = STAGES if stage == "both" else (stage,)
    return Task(stages=stages, n_cycles=(("slow", n_slow), ("fast", n_fast)), **kw)


def stage_refs(exp: Experiment, task: Task) -> dict[str, Reference]:
    """One cycle of each stage's reference (shortened to ``task.steps`` if set)."""
    cut = slice(None) if task.steps is None else slice(0, task.steps)
    return {s: Reference(*(a[cut] for a in exp.refs[s])) for s in task.stages}


class Stream(NamedTuple):
    """A recorded stream per stage: inputs (cycles, T, 18), targets (cycles, T, 6)."""

    x: dict[str, jax.Array]
    y: dict[str, jax.Array]


def record_stream(exp: Experiment, task: Task) -> Stream:
    """The samples ((q, qd, qdd_obs), u) of a CT run of the task's stages (one plant run)."""
    refs = stage_refs(exp, task)
    loop = make_closed_loop(exp.robot, LoopConfig(controller="ct", plant=task.plant))
    st = loop.init(refs[task.stages[0]].q[0], jnp.zeros(exp.robot.n), None)
    xs, ys = {}, {}
    for s in task.stages:
        n = task.cycles(s)
        ref = Reference(*(jnp.tile(a, (n, 1)) for a in refs[s]))
        st, log = loop.run(exp.model, exp.loop_params(), st, ref)
        x = jax.vmap(learner_input)(log.q, log.qd, log.qdd)
        xs[s] = x.reshape(n, -1, x.shape[-1])
        ys[s] = log.u.reshape(n, -1, log.u.shape[-1])
    return Stream(xs, ys)


class Metrics(NamedTuple):
    """What one configuration returns (stacked over configurations by the vmap)."""

    curves: dict[str, jax.Array]  #: stage -> (cycles, joints) error per cycle.
    rfs: jax.Array  #: (joints,) live RFs per output at the end.
    refused: jax.Array  #: (joints,) RFs refused for lack of capacity.


def make_run_one(exp: Experiment, task: Task, prior: str,
                 stream: Stream | None = None) -> Callable[[Hyper], Metrics]:
    """The pure function of one configuration's `Hyper` that the sweep vmaps."""
    refs = stage_refs(exp, task)
    n = exp.robot.n
    if task.kind == "loop":
        loop = make_closed_loop(exp.robot, LoopConfig(controller="lwpr", prior=prior,
                                                      mode=task.mode, plant=task.plant))

        def run_one(h: Hyper) -> Metrics:
            lw = jlwpr.at_limits(init_lwpr(exp.settings, params=h.lwpr))
            state = loop.init(refs[task.stages[0]].q[0], jnp.zeros(n), lw)
            params = LoopParams(gains=exp.gains, kappa=h.kappa)
            curves = {}
            for s in task.stages:
                state, curves[s] = run_cycles(loop, exp.model, params, state, refs[s],
                                              task.cycles(s))
            return Metrics(curves, jlwpr.num_rfs(state.lwpr), state.lwpr.n_refused)

        return run_one

    if stream is None:
        raise ValueError("a stream task needs the recorded stream (record_stream)")
    var = {s: jnp.var(stream.y[s].reshape(-1, n), axis=0) for s in task.stages}
    prior_fn = make_prior(exp.model, prior)

    def run_one(h: Hyper) -> Metrics:
        learner = jlwpr.prior_learner(prior_fn, mode=task.mode, kappa=h.kappa)
        state = jlwpr.at_limits(init_lwpr(exp.settings, params=h.lwpr))

        def sample(st, xy):
            yp, st = learner.predict(st, xy[0])
            st, _ = learner.update(st, xy[0], xy[1])
            return st, (yp - xy[1]) ** 2

        def cycle(st, xy):
            st, e2 = jax.lax.scan(sample, st, xy)
            return st, jnp.mean(e2, axis=0)

        curves = {}
        for s in task.stages:
            state, mse = jax.lax.scan(cycle, state, (stream.x[s], stream.y[s]))
            curves[s] = mse / var[s]
        return Metrics(curves, jlwpr.num_rfs(state), state.n_refused)

    return run_one


# ----------------------------------------------------------------------------- execution


def config_mesh(devices=None) -> Mesh:
    """A 1-D mesh over all devices (of all processes) with the axis ``"config"``."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("config",))


class Batched(NamedTuple):
    """A compiled sweep function over chunks of ``size`` configurations."""

    call: Callable[[Hyper], Metrics]  #: numpy Hyper (size, ...) -> numpy Metrics.
    size: int
    compile_s: float


def compile_batched(run_one: Callable[[Hyper], Metrics], example: Hyper, mesh: Mesh) -> Batched:
    """``jit(vmap(run_one))`` with the configuration axis sharded over ``mesh``, compiled once.

    ``example`` fixes the chunk size (a multiple of the mesh size). Inputs are placed with
    `jax.make_array_from_callback` (each process supplies its devices' rows; every process holds
    the whole chunk), outputs gathered to every process.
    """
    size = int(np.shape(example.kappa)[0])
    if size % mesh.size:
        raise ValueError(f"the chunk size {size} is not a multiple of the {mesh.size} devices")
    sh = NamedSharding(mesh, PartitionSpec("config"))
    fn = jax.jit(jax.vmap(run_one), in_shardings=sh, out_shardings=sh)

    def place(h: Hyper) -> Hyper:
        return jax.tree_util.tree_map(
            lambda a: jax.make_array_from_callback(np.shape(a), sh, lambda i, a=a: a[i]), h
        )

    t0 = time.perf_counter()
    compiled = fn.lower(place(example)).compile()
    compile_s = time.perf_counter() - t0

    def call(h: Hyper) -> Metrics:
        out = compiled(place(h))
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            return multihost_utils.process_allgather(out, tiled=True)
        return jax.device_get(out)

    return Batched(call, size, compile_s)


def _take(h: Hyper, idx: np.ndarray) -> Hyper:
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[idx], h)


def evaluate(exp: Experiment, task: Task, cfgs: Sequence[dict[str, Any]], *, chunk: int = 8,
             mesh: Mesh | None = None, stream: Stream | None = None,
             on_chunk: Callable[[list[dict]], None] | None = None,
             progress: Any = None) -> tuple[list[dict[str, Any]], dict[str, float]]:
    """Run complete configurations (all of `AXES` set) and return their rows, in order.

    Configurations are grouped by prior (one compilation per group), then run in chunks of
    ``chunk`` rounded up to a multiple of the device count. ``on_chunk(rows)`` is called after
    every chunk with its rows (the resumable results file appends them).

    Returns:
      (rows, compile_s per prior).
    """
    mesh = config_mesh() if mesh is None else mesh
    size = max(1, -(-chunk // mesh.size)) * mesh.size
    if task.kind == "stream" and stream is None:
        stream = record_stream(exp, task)
    rows: list[dict[str, Any] | None] = [None] * len(cfgs)
    compile_s: dict[str, float] = {}
    for prior in dict.fromkeys(c["prior"] for c in cfgs):
        idx = [i for i, c in enumerate(cfgs) if c["prior"] == prior]
        hyper = pack(exp, [cfgs[i] for i in idx])
        batched = None
        for start in range(0, len(idx), size):
            part = np.arange(start, min(start + size, len(idx)))
            padded = np.concatenate([part, np.full(size - len(part), part[-1])])
            h = _take(hyper, padded)
            if batched is None:
                batched = compile_batched(make_run_one(exp, task, prior, stream), h, mesh)
                compile_s[prior] = batched.compile_s
            out = batched.call(h)
            new = []
            for j, p in enumerate(part):
                m = jax.tree_util.tree_map(lambda a, j=j: np.asarray(a)[j], out)
                rows[idx[p]] = make_row(cfgs[idx[p]], m, task)
                new.append(rows[idx[p]])
            if on_chunk is not None:
                on_chunk(new)
            if progress is not None:
                progress.update(len(part))
    return [r for r in rows if r is not None], compile_s


def make_row(cfg: dict[str, Any], m: Metrics, task: Task) -> dict[str, Any]:
    """One results row: the configuration, per-stage errors, RF counts, status and reason."""
    row: dict[str, Any] = dict(key=config_key(cfg), **cfg)
    if isinstance(row.get("init_D"), tuple):
        row["init_D"] = list(row["init_D"])
    trained = []
    for s in task.stages:
        c = np.asarray(m.curves[s], dtype=np.float64)
        for label, k in (("initial", 0), ("trained", c.shape[0] - 1)):
            for j, v in enumerate(c[k]):
                row[f"{s}_{label}_j{j + 1}"] = float(v)
            row[f"{s}_{label}_avg"] = float(np.mean(c[k]))
        row[f"{s}_curve"] = [float(v) for v in c.mean(1)]
        trained.append(row[f"{s}_trained_avg"])
    reason = divergence({s: m.curves[s] for s in task.stages}, task.limit, UNITS[task.kind])
    status = "diverged" if reason else "ok"
    rfs = np.asarray(m.rfs)
    for j, v in enumerate(rfs):
        row[f"rfs_j{j + 1}"] = int(v)
    row["rfs_total"] = int(rfs.sum())
    row["refused_total"] = int(np.asarray(m.refused).sum())
    score = float(np.mean(trained))
    row["score"] = score if status == "ok" and math.isfinite(score) else None
    row["status"], row["reason"] = status, reason
    return row


# ----------------------------------------------------------------------------- results files


def _digest(obj) -> str:
    return hashlib.sha1(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:12]


def meta_of(exp: Experiment, task: Task) -> dict[str, Any]:
    """What must match for a results file to be resumed: the task and the base settings.

    ``digest`` (of both) is stored in every row of ``sweep.jsonl`` as well.
    """
    s, t = exp.settings.to_dict(), task.to_dict()
    meta = dict(task=t, settings=s, settings_digest=_digest(s),
                digest=_digest(dict(task=t, settings=s)), units=UNITS[task.kind])
    return json.loads(json.dumps(meta))  # as read back from the file


def _refuse(where: str, what: str) -> InputError:
    return InputError(f"{where}: {what}; pass fresh=True (--fresh) or another output folder")


def read_rows(path: str, digest: str | None = None) -> list[dict[str, Any]]:
    """Rows of a ``sweep.jsonl`` (a torn last line from an interruption is ignored).

    Raises:
      InputError: naming the file and line, on a line that is not a row (except a torn last
        one), or, if ``digest`` is given, a row of another digest (other settings or task).
    """
    if not os.path.exists(path):
        return []
    rows = []
    with open(path) as f:
        lines = f.read().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        where = f"{path}, line {i + 1}"
        try:
            r = json.loads(line)
        except json.JSONDecodeError as err:
            if i == len(lines) - 1:
                continue  # torn by an interruption mid-write
            raise _refuse(where, f"not a results row (invalid JSON: {err.msg})") from None
        if not isinstance(r, dict) or not isinstance(r.get("key"), str):
            raise _refuse(where, "not a results row (a JSON object with a 'key')")
        if digest is not None and r.get("digest") != digest:
            what = ("a row without a settings digest, computed under settings that cannot be "
                    "known" if "digest" not in r else
                    f"a row computed under other settings or another task (digest "
                    f"{r['digest']}; this sweep's is {digest})")
            raise _refuse(where, what)
        rows.append(r)
    return rows


LOCK_NAME = "sweep.lock"


@contextlib.contextmanager
def sweep_lock(out: str):
    """Hold an exclusive lock on ``out/sweep.lock`` (`fcntl.flock`, released on exit or death).

    Raises:
      InputError: if another sweep holds it.
    """
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, LOCK_NAME)
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            raise InputError(f"another sweep is writing {out} (process {holder} holds {path}); "
                             "wait for it to finish or use another output folder") from None
        f.truncate(0)
        f.write(f"{os.getpid()}\n")
        f.flush()
        try:
            yield path
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _write_atomic(path: str, text: str) -> None:
    """A temporary file in the same folder, then `os.replace` (never a half-written file)."""
    tmp = f"{path}.tmp{os.getpid()}"
    try:
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def open_results(out: str, meta: dict[str, Any], fresh: bool = False) -> dict[str, dict]:
    """Prepare the folder ``out`` for a sweep of ``meta`` (`meta_of`); its finished rows by key.

    Removes the old results if ``fresh``; writes ``sweep_meta.json``; drops a torn last line of
    ``sweep.jsonl``. Every write is atomic. Call it holding `sweep_lock`, in the writing process.

    Raises:
      InputError: if ``out`` holds the results of another task or base settings (the meta file
        or any row's digest), or a line that is not a row (`read_rows`).
    """
    meta_path, rows_path = os.path.join(out, "sweep_meta.json"), os.path.join(out, "sweep.jsonl")
    if fresh:
        for p in (meta_path, rows_path):
            if os.path.exists(p):
                os.remove(p)
    if os.path.exists(meta_path):
        try:
            with open(meta_path) as f:
                old = json.load(f)
        except json.JSONDecodeError as err:
            raise _refuse(meta_path, f"not valid JSON ({err.msg})") from None
        diff = [k for k in ("task", "settings") if old.get(k) != meta[k]]
        if diff:
            raise _refuse(out, f"it holds a sweep with a different {' and '.join(diff)}")
    rows = read_rows(rows_path, meta["digest"])
    if not os.path.exists(meta_path):
        _write_atomic(meta_path, json.dumps(meta, indent=1))
    if rows:  # drop a torn last line, if any
        with open(rows_path) as f:
            n_lines = sum(1 for line in f if line.strip())
        if n_lines != len(rows):
            _write_atomic(rows_path, "".join(json.dumps(r) + "\n" for r in rows))
    return {r["key"]: r for r in rows}


class SweepResult(NamedTuple):
    """The outcome of `run_sweep`."""

    rows: list[dict[str, Any]]  #: every requested configuration's row, in request order.
    n_computed: int  #: configurations computed now (the others came from the results file).
    compile_s: dict[str, float]  #: prior -> compile time (s).
    run_s: float  #: wall time of the computation (s), compilation included.
    meta: dict[str, Any]


def _agree(missing: np.ndarray, error: InputError | None) -> np.ndarray:
    """Process 0's mask of configurations to compute, sent to every process (only process 0
    reads the results file); a refusal there stops every process."""
    if jax.process_count() == 1:
        if error is not None:
            raise error
        return missing
    from jax.experimental import multihost_utils

    msg = np.concatenate([[error is not None], missing]).astype(np.int32)
    got = np.asarray(multihost_utils.broadcast_one_to_all(msg))
    if error is not None:
        raise error
    if got[0]:
        raise InputError("process 0 refused the results folder (see its message)")
    return got[1:].astype(bool)


def run_sweep(exp: Experiment, task: Task, cfgs: Sequence[dict[str, Any]], out: str, *,
              chunk: int = 8, mesh: Mesh | None = None, fresh: bool = False,
              include_default: bool = True, progress: bool = True, lock: bool = True,
              on_chunk: Callable[[list[dict]], None] | None = None) -> SweepResult:
    """Run a sweep into the folder ``out``, resuming from its ``sweep.jsonl``.

    Axes a configuration does not set come from the base settings (`default_config`), which
    is added as a configuration itself (``include_default``; its row has ``default: true``).
    Only process 0 reads and writes files, holding `sweep_lock` (unless ``lock`` is False: the
    caller holds it); it tells the others what to compute. Every row carries the ``digest`` of
    the task and the base settings (`meta_of`). Other processes' rows are those they computed.

    Raises:
      ValueError: on an invalid configuration; `InputError` if ``out`` holds the results of
        another task or base settings (pass ``fresh=True`` or another folder), a line that is
        not a row, or another sweep holds its lock.
    """
    base = default_config(exp.settings, cfgs[0].get("prior", "full") if cfgs else "full")
    todo = [complete(c, base) for c in cfgs]
    if include_default and config_key(base) not in {config_key(c) for c in todo}:
        todo.append(base)
    keys = [config_key(c) for c in todo]
    todo = [c for k, c in dict(zip(keys, todo, strict=True)).items()]  # drop duplicates
    keys = [config_key(c) for c in todo]
    pack(exp, todo)  # validate everything before any work
    writer = jax.process_index() == 0
    meta = meta_of(exp, task)
    rows_path = os.path.join(out, "sweep.jsonl")
    with contextlib.ExitStack() as stack:
        done, error = {}, None
        if writer:
            try:
                if lock:
                    stack.enter_context(sweep_lock(out))
                done = open_results(out, meta, fresh)
            except InputError as err:
                error = err
        mask = _agree(np.array([k not in done for k in keys]), error)
        missing = [c for c, m in zip(todo, mask, strict=True) if m]

        def append(new_rows):
            for r in new_rows:
                r["digest"] = meta["digest"]
            if writer:
                with open(rows_path, "a") as f:
                    f.write("".join(json.dumps(r) + "\n" for r in new_rows))
            if on_chunk is not None:
                on_chunk(new_rows)

        bar = None
        if progress and writer and missing:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(missing), unit="config", desc=f"sweep ({task.kind})")
        t0 = time.perf_counter()
        try:
            new, compile_s = evaluate(exp, task, missing, chunk=chunk, mesh=mesh,
                                      on_chunk=append, progress=bar) if missing else ([], {})
        finally:
            if bar is not None:
                bar.close()
        run_s = time.perf_counter() - t0
    for r in new:
        done[r["key"]] = r
    base_key = config_key(base)
    rows = [dict(done[k], default=k == base_key) for k in keys if k in done]
    return SweepResult(rows, len(missing), compile_s, run_s, meta)


def best_row(rows: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The non-diverged row with the lowest score (None if all diverged)."""
    ok = [r for r in rows if r.get("score") is not None]
    return min(ok, key=lambda r: r["score"]) if ok else None


def row_config(row: dict[str, Any]) -> dict[str, Any]:
    """The configuration of a results row."""
    return normalise_config({k: row[k] for k in AXES if k in row})


def init_D_label(v) -> str:
    """``2:50:0.5`` for per-block values, ``0.5`` for a scalar."""
    if isinstance(v, list | tuple):
        return ":".join(f"{x:g}" for x in v)
    return f"{v:g}"

