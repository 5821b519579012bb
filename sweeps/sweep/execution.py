"""Sharded execution: batches of configurations through their task's compiled pieces.

Configurations are grouped by controller (their static axes, prior kind and mode); each group
runs in batches of a fixed size (the last one padded). A batch runs the pieces of its task's
`Program` in turn, each one call of ``jit(vmap(program.run))`` whose configuration axis is
split over all `jax.devices()` by a 1-D mesh (`NamedSharding`), so one command uses every
device of a machine (and of all processes after `jax.distributed`). Between the pieces the
learners of the batch grow together (`jlwpr.growth.run_growing`), so a batch pays for the RFs its
learners hold, not for their ceiling; each store size compiles once per controller.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import jlwpr
from jlwpr import LWPRParams
from sweeps.cli import controller_name
from sweeps.experiment import Experiment
from sweeps.sweep import task as sweep_task
from sweeps.sweep.scoring import make_row
from sweeps.sweep.space import STATIC, pack
from sweeps.sweep.task import Metrics, Program, Stream, Task, record_stream


def config_mesh(devices=None) -> Mesh:
    """A 1-D mesh over all devices (of all processes) with the axis ``"config"``."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("config",))


class Compiled:
    """``jit(fn)`` compiled ahead of time once per input shape (the store sizes a sweep grows
    to), its outputs sharded by ``out_sharding``; ``compile_s`` sums the compilations."""

    def __init__(self, fn: Callable, out_sharding: Any):
        self._jit = jax.jit(fn, out_shardings=out_sharding)
        self._cache: dict[Any, Any] = {}
        self.compile_s = 0.0

    def __call__(self, *args):
        leaves, tree = jax.tree_util.tree_flatten(args)
        key = (tree, tuple((a.shape, a.dtype) for a in leaves))
        if key not in self._cache:
            t0 = time.perf_counter()
            self._cache[key] = self._jit.lower(*args).compile()
            self.compile_s += time.perf_counter() - t0
        return self._cache[key](*args)

    @property
    def sizes(self) -> int:
        """How many input shapes were compiled."""
        return len(self._cache)


class Batched(NamedTuple):
    """A task's `Program` for batches of configurations, sharded over a mesh."""

    program: Program
    init: Compiled  #: stacked hyperparameters -> the batch's carry.
    run: Compiled  #: (carry, piece) -> (carry, (configs, joints) squared errors summed).
    counts: Compiled  #: learners -> (live RFs, refused RFs), each (configs, joints).
    config: NamedSharding  #: the configuration axis split over the mesh.
    replicated: NamedSharding  #: what every process holds whole (the errors and counts).
    #: (stage, cycle, piece) -> the capacity a batch ran that piece at, where the next batch
    #: starts it (a batch like the last one then reruns no piece).
    plan: dict

    @property
    def compile_s(self) -> float:
        return self.init.compile_s + self.run.compile_s + self.counts.compile_s


def batched(program: Program, mesh: Mesh) -> Batched:
    """``program`` vmapped over configurations, their axis split over ``mesh`` (1-D)."""
    sh, rep = NamedSharding(mesh, PartitionSpec("config")), NamedSharding(mesh, PartitionSpec())
    return Batched(program, Compiled(jax.vmap(program.init), sh),
                   Compiled(jax.vmap(program.run, in_axes=(0, None)), (sh, rep)),
                   Compiled(lambda lw: (jlwpr.num_rfs(lw), lw.n_refused), rep), sh, rep, {})


def _place(tree, sharding: NamedSharding):
    """Host arrays as global arrays of ``sharding`` (each process supplies its devices' part)."""
    return jax.tree_util.tree_map(
        lambda a: jax.make_array_from_callback(np.shape(a), sharding, lambda i, a=a: a[i]), tree
    )


def run_batch(b: Batched, task: Task, h: LWPRParams, progress: Any = None) -> Metrics:
    """The task for a batch of configurations (stacked ``h``, a multiple of the mesh size).

    The pieces run in turn on every configuration at once; before each, and again where a
    piece overflowed, the learners of all configurations grow together, to the largest need
    (`jlwpr.growth.run_growing`): the same results as learners allocated at their ceilings, at the
    cost of the sizes they use. A piece starts at least at the capacity the previous batch ran
    it at (``b.plan``). ``progress`` (a tqdm bar) names the stage and cycle.
    """
    size = int(np.shape(jax.tree_util.tree_leaves(h)[0])[0])
    if size % b.config.mesh.size:
        raise ValueError(f"the batch of {size} is not a multiple of the {b.config.mesh.size} "
                         "devices")
    p = b.program
    carry = b.init(_place(h, b.config))

    def put(c, lw):
        return p.put(c, jax.device_put(lw, b.config))

    curves = {}
    for s in task.stages:
        cycles = []
        for c in range(task.cycles(s)):
            if progress is not None:
                progress.set_postfix(stage=s, cycle=f"{c + 1}/{task.cycles(s)}")
            total = 0.0
            for k, piece in enumerate(p.pieces(s, c)):
                piece, key = _place(piece, b.replicated), (s, c, k)
                lw = p.get(carry)
                if b.plan.get(key, 0) > lw.config.capacity:
                    carry = put(carry, jlwpr.growth.resize(lw, capacity=b.plan[key]))
                carry, e = jlwpr.growth.run_growing(lambda cr, x=piece: b.run(cr, x), carry, p.get, put)
                b.plan[key] = p.get(carry).config.capacity
                total = total + np.asarray(e)
            cycles.append(p.error(s, total))
        curves[s] = np.stack(cycles, axis=1)
    rfs, refused = b.counts(p.get(carry))
    return Metrics(curves, np.asarray(rfs), np.asarray(refused))


def _take(tree, idx: np.ndarray):
    return jax.tree_util.tree_map(lambda a: np.asarray(a)[idx], tree)


def evaluate(exp: Experiment, task: Task, cfgs: Sequence[dict[str, Any]], *, chunk: int = 8,
             mesh: Mesh | None = None, stream: Stream | None = None,
             on_chunk: Callable[[list[dict]], None] | None = None,
             progress: Any = None) -> tuple[list[dict[str, Any]], dict[str, float]]:
    """Run complete configurations (every axis set) and return their rows, in order.

    Configurations are grouped by controller (one compilation per group), then run in chunks of
    ``chunk`` rounded up to a multiple of the device count. ``on_chunk(rows)`` is called after
    every chunk with its rows (the resumable results file appends them).

    Returns:
      (rows, compile_s per controller, `sweeps.cli.controller_name`).
    """
    mesh = config_mesh() if mesh is None else mesh
    size = max(1, -(-chunk // mesh.size)) * mesh.size
    if task.kind == "stream" and stream is None:
        stream = record_stream(exp, task)
    rows: list[dict[str, Any] | None] = [None] * len(cfgs)
    compile_s: dict[str, float] = {}
    for static in dict.fromkeys(tuple(c[k] for k in STATIC) for c in cfgs):
        idx = [i for i, c in enumerate(cfgs) if tuple(c[k] for k in STATIC) == static]
        prior, mode = static
        hyper = pack(exp, [cfgs[i] for i in idx])
        b = batched(sweep_task.make_program(exp, task, prior, stream, mode), mesh)
        for start in range(0, len(idx), size):
            part = np.arange(start, min(start + size, len(idx)))
            padded = np.concatenate([part, np.full(size - len(part), part[-1])])
            out = run_batch(b, task, _take(hyper, padded), progress)
            compile_s[controller_name(prior, mode)] = b.compile_s
            new = []
            for j, p in enumerate(part):
                rows[idx[p]] = make_row(cfgs[idx[p]], _take(out, j), task)
                new.append(rows[idx[p]])
            if on_chunk is not None:
                on_chunk(new)
            if progress is not None:
                progress.update(len(part))
    return [r for r in rows if r is not None], compile_s
