"""The protocol of docs/experiment.md §6: stages, RMS per cycle, the table rows.

A learner runs the slow asterisk for ``n_slow`` whole cycles, then (carrying the plant state and
the LWPR model over) the fast one for ``n_fast`` cycles, learning throughout. The RMS joint error
of every cycle is recorded; a table row "after S s of training" is the cycle in progress at time S,
i.e. cycle index floor(S / T_cycle) (Table 1: slow 90 s -> cycle 8, [86.4, 97.2] s; fast 45 s ->
cycle 20, [43.2, 45.36] s; Table 2: slow 150 s -> cycle 13, fast 60 s -> cycle 27) [ours: the
paper does not say how its times align with cycles]. "initial" is cycle 0. CT runs one cycle of
each trajectory (no learning: its cycles are alike; the plant starts at rest on the reference).

`run_stage` calls the jitted scan of a chunk from Python (for progress bars, to keep the logs and
to grow the learner between chunks); a sweep runs the same chunks for a batch of configurations
(`sweeps.sweep.execution`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np

import jlwpr
from sweeps.closed_loop import ClosedLoop, LoopParams, LoopState, Reference
from sweeps.trajectory import SPEEDS, cycle_time


@dataclasses.dataclass(frozen=True)
class Protocol:
    """Training times of one table (s)."""

    name: str
    slow_train_s: float
    fast_train_s: float

    def eval_cycles(self) -> tuple[int, int]:
        """Indices of the evaluated slow and fast cycles (module docstring)."""
        ts, tf = cycle_time(SPEEDS["slow"]), cycle_time(SPEEDS["fast"])
        return int(math.floor(self.slow_train_s / ts + 1e-9)), int(
            math.floor(self.fast_train_s / tf + 1e-9)
        )

    def n_cycles(self) -> tuple[int, int]:
        """Cycles to run on slow and on fast."""
        s, f = self.eval_cycles()
        return s + 1, f + 1


TABLE1 = Protocol("table1", 90.0, 45.0)
TABLE2 = Protocol("table2", 150.0, 60.0)
QUICK1 = Protocol("table1", 21.6, 4.32)  # --protocol quick: 2 slow + 2 fast training cycles
QUICK2 = Protocol("table2", 32.4, 6.48)  # --protocol quick: 3 slow + 3 fast training cycles
SMOKE1 = Protocol("table1", 10.8, 2.16)  # --protocol smoke (tests): 1 + 1 training cycles
SMOKE2 = Protocol("table2", 10.8, 2.16)
PROTOCOLS = {"full": (TABLE1, TABLE2), "quick": (QUICK1, QUICK2), "smoke": (SMOKE1, SMOKE2)}


DIVERGE_DEG = 30.0
"""RMS joint error (deg) of a cycle above which a closed loop counts as diverged [ours]: the
threshold of `sweeps.grid`'s rows and of `sweeps.paper`'s controllers."""


def divergence(curves: dict, limit: float, units: str = "deg") -> str:
    """Why error curves (stage -> (cycles, joints)) count as diverged; "" if every error is
    finite and at most ``limit``. The first stage (in order) with a problem is named."""
    for s, c in curves.items():
        c = np.asarray(c, dtype=np.float64).reshape(np.shape(c)[0], -1)
        bad = ~np.isfinite(c).all(1)
        if bad.any():
            return f"non-finite error in {s} cycle {int(np.argmax(bad))}"
        over = c.max(1) > limit
        if over.any():
            k = int(np.argmax(over))
            return f"error {float(np.max(c[k])):.3g} {units} > {limit:g} in {s} cycle {k}"
    return ""


def rms_deg(q, q_ref) -> np.ndarray:
    """RMS joint error (deg) over the rows, per joint, (n,)."""
    e = np.rad2deg(np.asarray(q) - np.asarray(q_ref))
    return np.sqrt(np.mean(e**2, axis=0))


RF_EVERY = 40
"""Control steps between two samples of the RF counts in `StageResult.n_rfs` (0.1 s)."""


class StageResult(NamedTuple):
    """Per-cycle results of one stage (one trajectory)."""

    rms: np.ndarray  #: (cycles, n) deg.
    n_rfs: np.ndarray  #: (samples, n_out) RFs per output, every ``rf_every`` steps.
    q_logs: dict  #: cycle index -> (T, n) joint positions of the kept cycles.


def _run_chunk(loop: ClosedLoop, model, params: LoopParams, state: LoopState, ref: Reference):
    """One jitted chunk of the loop; an LWPR learner grows between chunks, and a chunk that
    needed more room than its learner had is run again from its start (`jlwpr.growth.run_growing`)."""
    if state.lwpr is None:
        return loop.run(model, params, state, ref)
    return jlwpr.growth.run_growing(
        lambda s: loop.run(model, params, s, ref), state,
        get=lambda s: s.lwpr, put=lambda s, lw: s._replace(lwpr=lw),
    )


def run_stage(
    loop: ClosedLoop,
    model,
    params: LoopParams,
    state: LoopState,
    ref: Reference,
    n_cycles: int,
    *,
    keep=(),
    rf_every: int = RF_EVERY,
    chunk: int | None = None,
    progress=None,
    label: str | None = None,
    stop=None,
) -> tuple[LoopState, StageResult]:
    """Run ``n_cycles`` cycles of ``ref``, keeping the joint logs of the cycles in ``keep``.

    Each cycle is run as jitted scans over ``chunk`` control steps (default: the whole cycle),
    between which the learner grows (`_run_chunk`); ``progress`` (a tqdm bar) advances by one per
    cycle, its postfix naming ``label`` (the controller), the cycle's RMS error and the RFs;
    a set ``stop`` (a `threading.Event`) raises `KeyboardInterrupt` before the next chunk;
    a common chunk length for the slow and the fast reference (864 steps = one fast cycle = a
    fifth of a slow one) compiles the loop once for both.
    """
    T = ref.q.shape[0]
    chunk = T if chunk is None else chunk
    if T % chunk:
        raise ValueError(f"the cycle ({T} steps) is not a whole number of chunks of {chunk}")
    pieces = [Reference(*(a[i : i + chunk] for a in ref)) for i in range(0, T, chunk)]
    rms, rfs, qs = [], [], {}
    for c in range(n_cycles):
        logs = []
        for piece in pieces:
            if stop is not None and stop.is_set():
                raise KeyboardInterrupt
            state, log = _run_chunk(loop, model, params, state, piece)
            logs.append((np.asarray(log.q), np.asarray(log.n_rfs)))
        q = np.concatenate([a for a, _ in logs])
        n_rfs = np.concatenate([b for _, b in logs])
        rms.append(rms_deg(q, ref.q))
        rfs.append(n_rfs[rf_every - 1 :: rf_every])
        if c in keep or (c - n_cycles) in keep:
            qs[c] = q
        if progress is not None:
            progress.update(1)
            progress.set_postfix({**({"run": label} if label else {}),
                                  "rms": f"{rms[-1].mean():.3f}", "rfs": int(rfs[-1][-1].sum())})
    return state, StageResult(np.stack(rms), np.concatenate(rfs), qs)

