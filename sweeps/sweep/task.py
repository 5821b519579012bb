"""What every configuration of a sweep runs: the task, its recorded stream, its `Program`.

- ``loop``: the closed loop of the paper's protocol (docs/experiment.md §6,
  `sweeps.protocol`), the slow asterisk for ``n_slow`` cycles then the fast one for ``n_fast``
  cycles, learning throughout (or one stage alone, from a fresh learner). Error: RMS joint error
  per cycle (deg).
- ``stream``: the learner alone on a recorded stream, the learning samples (x, u) of a CT run of
  the same protocol, x = (q, qd, qdd_obs) or, under ``Settings.sample == "desired"``,
  (q, qd, qdd_d) (`sweeps.closed_loop.sample_input`): per sample an a-priori prediction (creating prior RFs, paper Fig. 1)
  then an update. Error: nMSE of the a-priori torque prediction per cycle (the squared error's
  mean over the cycle divided by the variance of the stage's torques, per joint).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

import jlwpr
from dynamics.priors import make_prior
from sweeps import settings as settings_lib
from sweeps.closed_loop import (
    LoopConfig,
    LoopParams,
    LoopState,
    Reference,
    make_closed_loop,
    sample_input,
)
from sweeps.experiment import STAGES, Experiment
from sweeps.protocol import DIVERGE_DEG, PROTOCOLS
from sweeps.settings import init_lwpr

TASKS = ("loop", "stream")
UNITS = {"loop": "deg", "stream": "nMSE"}


@dataclasses.dataclass(frozen=True)
class Task:
    """What every configuration of a sweep runs (static; hashable).

    Attributes:
      kind: ``"loop"`` or ``"stream"`` (module docstring).
      stages: the stages run in order, a subset of ``("slow", "fast")``.
      n_cycles: cycles per stage, e.g. ``(("slow", 3), ("fast", 5))``.
      plant: ``"brax"`` or ``"native"``.
      steps: if set, a "cycle" is only the first ``steps`` control steps (for tests).
      diverge_at: error above which a configuration is flagged (deg for loop, nMSE for stream).
    """

    kind: str = "loop"
    stages: tuple[str, ...] = STAGES
    n_cycles: tuple[tuple[str, int], ...] = (("slow", 3), ("fast", 5))
    plant: str = "brax"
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

    @property
    def units(self) -> str:
        """The units of the task's error (`UNITS`)."""
        return UNITS[self.kind]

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
    """The learning samples (x, u) of a CT run of the task's stages (one plant run), x of the
    settings' reading (``exp.settings.sample``, `sweeps.closed_loop.sample_input`)."""
    refs = stage_refs(exp, task)
    sample = exp.settings.sample
    loop = make_closed_loop(exp.robot, LoopConfig(controller="ct", plant=task.plant,
                                                  sample=sample))
    st = loop.init(refs[task.stages[0]].q[0], jnp.zeros(exp.robot.n), None)
    xs, ys = {}, {}
    for s in task.stages:
        n = task.cycles(s)
        ref = Reference(*(jnp.tile(a, (n, 1)) for a in refs[s]))
        st, log = loop.run(exp.model, exp.loop_params(), st, ref)
        x = jax.vmap(lambda q, qd, a, d: sample_input(sample, q, qd, a, d))(
            log.q, log.qd, log.qdd, ref.qdd)
        xs[s] = x.reshape(n, -1, x.shape[-1])
        ys[s] = log.u.reshape(n, -1, log.u.shape[-1])
    return Stream(xs, ys)


class Metrics(NamedTuple):
    """What a configuration's run gives (for a batch, each with a leading configuration axis)."""

    curves: dict[str, np.ndarray]  #: stage -> (cycles, joints) error per cycle.
    rfs: np.ndarray  #: (joints,) live RFs per output at the end.
    refused: np.ndarray  #: (joints,) RFs refused for lack of capacity.


class Program(NamedTuple):
    """A task for one configuration as compiled pieces run in turn, between which a sweep grows
    the learners of all its configurations (`sweeps.sweep.execution`).

    Every cycle of a stage is cut into pieces of one length, common to the stages (the gcd of
    their cycles: 864 control steps, one fast cycle and a fifth of a slow one), so each store
    size compiles one program for both stages.
    """

    #: hyperparameters -> carry (the learner at its start size).
    init: Callable[[jlwpr.LWPRParams], Any]
    #: (carry, piece) -> (carry, (joints,) the squared error summed over the piece's steps).
    run: Callable[[Any, Any], tuple[Any, jax.Array]]
    pieces: Callable[[str, int], list]  #: (stage, cycle) -> the cycle's pieces in order.
    #: (stage, (..., joints) sums over a cycle's pieces) -> the cycle's error.
    error: Callable[[str, Any], Any]
    get: Callable[[Any], jlwpr.LWPRState]  #: the learner inside a carry.
    put: Callable[[Any, jlwpr.LWPRState], Any]  #: the carry with another learner.


def _cut(T: dict[str, int]) -> int:
    """The piece length: the largest that divides every stage's cycle."""
    return math.gcd(*T.values())


def _batched_learner(settings, h: jlwpr.LWPRParams) -> jlwpr.LWPRState:
    """The closed loop's learner (`init_lwpr`) with its whole active set updated at once and its
    passes over all slots: under ``vmap`` a loop over its blocks would select the batch's store
    at every trip, and every branch of the live prefix's switch would run."""
    return jlwpr.growth.resize(init_lwpr(settings, params=h, start=settings_lib.BATCH_CAPACITY),
                               active_block=0, live_prefix=False)


def make_program(exp: Experiment, task: Task, prior: str, stream: Stream | None = None,
                 mode: str = "taylor") -> Program:
    """The `Program` of one configuration's learner hyperparameters (a `jlwpr.LWPRParams`,
    kappa among them) for the controller of a prior kind and a mode (the configuration's static
    axes), learning from samples of the base settings' reading (``exp.settings.sample``, a
    base setting of the sweep, in its digest). Its learner starts as the closed loop's (`sweeps.settings.init_lwpr`: at most
    ``BATCH_CAPACITY`` slots per output, the search off, the active set in one block) and grows
    to ``settings.capacity``.

    Errors per cycle: the RMS joint error (deg) for ``loop``, sqrt(sum / T); the a-priori nMSE
    for ``stream``, sum / T / var(torque) per joint.
    """
    n = exp.robot.n
    if task.kind == "loop":
        refs = stage_refs(exp, task)
        T = {s: refs[s].q.shape[0] for s in task.stages}
        L = _cut(T)
        cut = {s: [Reference(*(a[i : i + L] for a in refs[s])) for i in range(0, T[s], L)]
               for s in task.stages}
        loop = make_closed_loop(exp.robot, LoopConfig(controller="lwpr", prior=prior,
                                                      mode=mode, plant=task.plant,
                                                      sample=exp.settings.sample))
        params = LoopParams(gains=exp.gains)

        def init(h: jlwpr.LWPRParams) -> LoopState:
            lw = _batched_learner(exp.settings, h)
            return loop.init(refs[task.stages[0]].q[0], jnp.zeros(n), lw)

        def run(state: LoopState, ref: Reference) -> tuple[LoopState, jax.Array]:
            state, log = loop.run(exp.model, params, state, ref)
            return state, jnp.sum(jnp.rad2deg(log.q - ref.q) ** 2, axis=0)

        return Program(init, run, lambda s, c: cut[s], lambda s, e: np.sqrt(e / T[s]),
                       get=lambda c: c.lwpr, put=lambda c, lw: c._replace(lwpr=lw))

    if stream is None:
        raise ValueError("a stream task needs the recorded stream (record_stream)")
    T = {s: stream.x[s].shape[1] for s in task.stages}
    L = _cut(T)
    var = {s: np.var(np.asarray(stream.y[s]).reshape(-1, n), axis=0) for s in task.stages}
    learner = jlwpr.with_prior(None, make_prior(exp.model, prior), mode=mode, fixed_sizes=True)

    def sample(st: jlwpr.LWPRState, xy):
        st, pred = learner.predict(st, xy[0])
        st, _ = learner.update(st, xy[0], xy[1])
        return st, (pred.mean - xy[1]) ** 2

    def run(state: jlwpr.LWPRState, xy) -> tuple[jlwpr.LWPRState, jax.Array]:
        state, e2 = jax.lax.scan(sample, state, xy)
        return state, jnp.sum(e2, axis=0)

    def pieces(s: str, c: int) -> list:
        x, y = stream.x[s][c], stream.y[s][c]
        return [(x[i : i + L], y[i : i + L]) for i in range(0, T[s], L)]

    return Program(lambda h: _batched_learner(exp.settings, h), run, pieces,
                   lambda s, e: e / T[s] / var[s], get=lambda c: c, put=lambda c, lw: lw)
