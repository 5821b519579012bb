"""Sharded execution: every configuration of a prior kind through one compiled program.

Configurations are grouped by controller (their static axes, prior kind and mode); each group runs in chunks of a fixed size (the last
one padded), every chunk one call of the same compiled ``jit(vmap(run_one))`` whose
configuration axis is split over all `jax.devices()` by a 1-D mesh (`NamedSharding`), so one
command uses every device of a machine (and of all processes after `jax.distributed`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jlwpr import LWPRParams
from sweeps.cli import controller_name
from sweeps.experiment import Experiment
from sweeps.sweep import task as sweep_task
from sweeps.sweep.scoring import make_row
from sweeps.sweep.space import STATIC, pack
from sweeps.sweep.task import Metrics, Stream, Task, record_stream


def config_mesh(devices=None) -> Mesh:
    """A 1-D mesh over all devices (of all processes) with the axis ``"config"``."""
    devices = jax.devices() if devices is None else devices
    return Mesh(np.asarray(devices), ("config",))


class Batched(NamedTuple):
    """A compiled sweep function over chunks of ``size`` configurations."""

    call: Callable[[LWPRParams], Metrics]  #: stacked (size, ...) numpy -> numpy Metrics.
    size: int
    compile_s: float


def compile_batched(run_one: Callable[[LWPRParams], Metrics], example: LWPRParams,
                    mesh: Mesh) -> Batched:
    """``jit(vmap(run_one))`` with the configuration axis sharded over ``mesh``, compiled once.

    ``example`` fixes the chunk size (a multiple of the mesh size). Inputs are placed with
    `jax.make_array_from_callback` (each process supplies its devices' rows; every process holds
    the whole chunk), outputs gathered to every process.
    """
    size = int(np.shape(jax.tree_util.tree_leaves(example)[0])[0])
    if size % mesh.size:
        raise ValueError(f"the chunk size {size} is not a multiple of the {mesh.size} devices")
    sh = NamedSharding(mesh, PartitionSpec("config"))
    fn = jax.jit(jax.vmap(run_one), in_shardings=sh, out_shardings=sh)

    def place(h: LWPRParams) -> LWPRParams:
        return jax.tree_util.tree_map(
            lambda a: jax.make_array_from_callback(np.shape(a), sh, lambda i, a=a: a[i]), h
        )

    t0 = time.perf_counter()
    compiled = fn.lower(place(example)).compile()
    compile_s = time.perf_counter() - t0

    def call(h: LWPRParams) -> Metrics:
        out = compiled(place(h))
        if jax.process_count() > 1:
            from jax.experimental import multihost_utils

            return multihost_utils.process_allgather(out, tiled=True)
        return jax.device_get(out)

    return Batched(call, size, compile_s)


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
        batched = None
        for start in range(0, len(idx), size):
            part = np.arange(start, min(start + size, len(idx)))
            padded = np.concatenate([part, np.full(size - len(part), part[-1])])
            h = _take(hyper, padded)
            if batched is None:
                run_one = sweep_task.make_run_one(exp, task, prior, stream, mode)
                batched = compile_batched(run_one, h, mesh)
                compile_s[controller_name(prior, mode)] = batched.compile_s
            out = batched.call(h)
            new = []
            for j, p in enumerate(part):
                rows[idx[p]] = make_row(cfgs[idx[p]], _take(out, j), task)
                new.append(rows[idx[p]])
            if on_chunk is not None:
                on_chunk(new)
            if progress is not None:
                progress.update(len(part))
    return [r for r in rows if r is not None], compile_s
