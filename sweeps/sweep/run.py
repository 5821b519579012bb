"""A whole sweep into a results folder: resume, compute what is missing, append as it goes."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import jax
import numpy as np
from jax.sharding import Mesh

from sweeps.experiment import Experiment
from sweeps.settings import InputError
from sweeps.sweep import execution, results
from sweeps.sweep.space import complete, config_key, default_config, pack
from sweeps.sweep.task import Task


class SweepResult(NamedTuple):
    """The outcome of `run_sweep`."""

    rows: list[dict[str, Any]]  #: every requested configuration's row, in request order.
    n_computed: int  #: configurations computed now (the others came from the results file).
    compile_s: dict[str, float]  #: controller -> compile time (s).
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


def _requested(exp: Experiment, cfgs: Sequence[dict[str, Any]], include_default: bool
               ) -> tuple[list[dict[str, Any]], str]:
    """The complete configurations to run, without duplicates, and the default's key."""
    first = cfgs[0] if cfgs else {}
    base = default_config(exp.settings, first.get("prior", "full"), first.get("mode", "taylor"))
    todo = [complete(c, base) for c in cfgs]
    if include_default:
        todo.append(base)
    todo = list({config_key(c): c for c in todo}.values())
    pack(exp, todo)  # validate everything before any work
    return todo, config_key(base)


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
    todo, base_key = _requested(exp, cfgs, include_default)
    keys = [config_key(c) for c in todo]
    writer = jax.process_index() == 0
    meta = results.meta_of(exp, task)
    with contextlib.ExitStack() as stack:
        done, error = {}, None
        if writer:
            try:
                if lock:
                    stack.enter_context(results.sweep_lock(out))
                done = results.open_results(out, meta, fresh)
            except InputError as err:
                error = err
        mask = _agree(np.array([k not in done for k in keys]), error)
        missing = [c for c, m in zip(todo, mask, strict=True) if m]

        def append(new_rows):
            for r in new_rows:
                r["digest"] = meta["digest"]
            if writer:
                results.append_rows(out, new_rows)
            if on_chunk is not None:
                on_chunk(new_rows)

        bar = None
        if progress and writer and missing:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(missing), unit="config", desc=f"sweep ({task.kind})")
        t0 = time.perf_counter()
        try:
            new, compile_s = execution.evaluate(
                exp, task, missing, chunk=chunk, mesh=mesh, on_chunk=append, progress=bar
            ) if missing else ([], {})
        finally:
            if bar is not None:
                bar.close()
        run_s = time.perf_counter() - t0
    for r in new:
        done[r["key"]] = r
    rows = [dict(done[k], default=k == base_key) for k in keys if k in done]
    return SweepResult(rows, len(missing), compile_s, run_s, meta)
