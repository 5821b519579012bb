"""Hyperparameter sweeps as one compiled, vmapped and sharded program (`python -m sweeps.grid`).

A sweep runs a list of configurations, each a dict of hyperparameters, on one task, and writes
one row per configuration to a resumable results folder. One module per concern:

- `sweeps.sweep.space`: the search space (axes, grids, random search, the base configuration,
  the traced values of a batch, `pack`);
- `sweeps.sweep.task`: what a configuration runs (the closed loop, or the learner on a recorded
  CT stream) as a `Program` of pure pieces that the sweep vmaps;
- `sweeps.sweep.execution`: batches of configurations through those pieces, sharded over every
  device, the learners growing between pieces;
- `sweeps.sweep.scoring`: a configuration's results row, its score and divergence flag;
- `sweeps.sweep.results`: the resumable ``sweep.jsonl``, its meta file and lock;
- `sweeps.sweep.run`: `run_sweep`, the four above in order;
- `sweeps.sweep.report`: the files and figures of a finished sweep.
"""

from sweeps.sweep.execution import Batched, Compiled, batched, config_mesh, evaluate, run_batch
from sweeps.sweep.results import meta_of, open_results, read_rows, sweep_lock
from sweeps.sweep.run import SweepResult, run_sweep
from sweeps.sweep.scoring import best_row, make_row
from sweeps.sweep.space import (
    AXES,
    RANDOM_RANGES,
    STATIC,
    TRACED,
    complete,
    config_key,
    default_config,
    grid,
    normalise_config,
    pack,
    random_search,
    row_config,
    settings_for,
)
from sweeps.sweep.task import (
    TASKS,
    UNITS,
    Metrics,
    Program,
    Stream,
    Task,
    make_program,
    protocol_task,
    record_stream,
    stage_refs,
)

__all__ = [
    "AXES",
    "Batched",
    "Compiled",
    "Metrics",
    "Program",
    "RANDOM_RANGES",
    "STATIC",
    "Stream",
    "SweepResult",
    "TASKS",
    "TRACED",
    "Task",
    "UNITS",
    "best_row",
    "batched",
    "complete",
    "config_key",
    "config_mesh",
    "default_config",
    "evaluate",
    "grid",
    "make_row",
    "make_program",
    "meta_of",
    "normalise_config",
    "open_results",
    "pack",
    "protocol_task",
    "random_search",
    "read_rows",
    "run_batch",
    "record_stream",
    "row_config",
    "run_sweep",
    "settings_for",
    "stage_refs",
    "sweep_lock",
]
