"""The benchmarks' one timing helper: compile time apart from steady-state time.

Compile time is what JAX itself reports through ``jax.monitoring`` (tracing, lowering to MLIR
and the backend compile), so it is counted apart also for eager code that compiles inside
(`jlwpr.fit`, which grows between compiled chunks). Steady-state time is the fastest (or the
median) of repeated calls after a first one, each waited for with ``jax.block_until_ready``.
Import JAX's configuration (``dynamics.runtime.configure``) before this module's functions run.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from typing import Any, NamedTuple

import jax
import numpy as np

COMPILE_EVENTS = (  # the jax.monitoring durations that make up a compilation
    "/jax/core/compile/jaxpr_trace_duration",
    "/jax/core/compile/jaxpr_to_mlir_module_duration",
    "/jax/core/compile/backend_compile_duration",
)


class Clock:
    """Seconds JAX spent compiling while the clock ran (`compile_clock`)."""

    def __init__(self) -> None:
        self.compile_s = 0.0

    def __call__(self, event: str, seconds: float, **_: Any) -> None:
        if event in COMPILE_EVENTS:
            self.compile_s += seconds


@contextlib.contextmanager
def compile_clock() -> Iterator[Clock]:
    """``with compile_clock() as c: ...``; afterwards ``c.compile_s`` holds the seconds JAX spent
    tracing and compiling inside the block."""
    clock = Clock()
    jax.monitoring.register_event_duration_secs_listener(clock)
    try:
        yield clock
    finally:
        jax.monitoring.unregister_event_duration_listener(clock)


class Timing(NamedTuple):
    """One timed function: the first call (compilations included), the seconds of it spent
    compiling, and the steady-state seconds of one later call."""

    first_s: float
    compile_s: float
    steady_s: float
    times: tuple[float, ...]  # the seconds of each call after the first
    result: Any  # the last call's result

    def row(self, **extra: Any) -> dict:
        """The figures as a JSON-ready dict (without the result)."""
        return dict(first_s=self.first_s, compile_s=self.compile_s, steady_s=self.steady_s,
                    times=list(self.times), **extra)


def timed(fn: Callable, *args: Any, repeat: int = 3, min_time: float = 0.0,
          max_calls: int = 10_000, stat: str = "min") -> Timing:
    """Time ``fn(*args)``: one first call (its compile seconds counted by `compile_clock`), then
    at least ``repeat`` calls and at least ``min_time`` seconds of calls (at most ``max_calls``);
    ``steady_s`` is their minimum (``stat="min"``: the other tenants of a shared machine only
    add time) or their median (``stat="median"``)."""
    if stat not in ("min", "median"):
        raise ValueError(f"stat must be 'min' or 'median', got {stat!r}")
    with compile_clock() as clock:
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        first = time.perf_counter() - t0
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < max_calls and (
        len(times) < repeat or time.perf_counter() - start < min_time
    ):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    steady = (min(times) if stat == "min" else float(np.median(times))) if times else float("nan")
    return Timing(first, clock.compile_s, steady, tuple(times), out)


def compiled(fn: Callable, *args: Any, **static: Any) -> tuple[Any, float]:
    """``(jax.jit(fn).lower(*args).compile(), seconds)``: ahead-of-time compilation, timed.
    ``fn`` may already be jitted; ``static`` names its static keyword arguments' values."""
    f = fn if hasattr(fn, "lower") else jax.jit(fn)
    t0 = time.perf_counter()
    c = f.lower(*args, **static).compile()
    return c, time.perf_counter() - t0


def machine() -> dict:
    """What the figures were measured on."""
    import os
    import platform

    return dict(platform=platform.platform(), python=platform.python_version(),
                cpus=os.cpu_count(), jax=jax.__version__, backend=jax.default_backend(),
                devices=[str(d) for d in jax.devices()], load_average=os.getloadavg())
