"""Batched prediction of a large model: time, compilations and memory by batch size.

Usage::

    python -m benchmarks.bench_predict [--samples 48000] [--init-d 25] [--capacity 16384]
                                        [--batches 100,1000,10000] [--conf] [--out FILE.json]

The model: one output (joint 1) of the 18-D Puma stream, ``init(18, 1, capacity_limit=16384,
init_D=25, w_gen=0.2, init_alpha=50, norm_in=std, norm_out=std)``, float64, one thread, one
`fit` over ``--samples`` samples (48,000: about 10,000 RFs; narrow RFs, a stress case of the
store, not a learner to use). Then for each batch size B, B queries (the stream's inputs
repeated) go through ``jlwpr.predict(state, X)`` (its defaults: cutoff 0.001, no confidence
bounds unless ``--conf``) eagerly, as users call it. It prints, per B, the first call's seconds
with the seconds JAX spent compiling in it, a second call's seconds, and the peak of the
process's resident memory above its level before the call (sampled every millisecond from
``/proc/self/statm``); and the store's bytes per slot and per live RF.
"""

from __future__ import annotations

import argparse
import json
import os
import threading
import time

from dynamics.runtime import configure


class PeakRSS:
    """``with PeakRSS() as m: ...``; afterwards ``m.above_mb`` is the highest resident memory
    seen while the block ran, less the resident memory at its start (Linux; None elsewhere)."""

    PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096

    def __init__(self, period_s: float = 0.001) -> None:
        self.period_s = period_s
        self.above_mb: float | None = None

    @classmethod
    def _rss(cls) -> int | None:
        try:
            with open("/proc/self/statm") as f:
                return int(f.read().split()[1]) * cls.PAGE
        except OSError:
            return None

    def __enter__(self) -> PeakRSS:
        self._start = self._rss()
        self._peak = self._start
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, daemon=True)
        self._thread.start()
        return self

    def _watch(self) -> None:
        while not self._stop.is_set():
            rss = self._rss()
            if rss is not None and self._peak is not None:
                self._peak = max(self._peak, rss)
            time.sleep(self.period_s)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()
        if self._start is not None:
            self.above_mb = max(self._peak, self._rss() or 0) / 1e6 - self._start / 1e6


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--samples", type=int, default=48000)
    p.add_argument("--init-d", type=float, default=25.0)
    p.add_argument("--capacity", type=int, default=16384)
    p.add_argument("--batches", default="100,1000,10000",
                   help="comma-separated batch sizes, timed in this order")
    p.add_argument("--conf", action="store_true", help="with the confidence bounds")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)
    try:
        batches = [int(b) for b in args.batches.split(",")]
    except ValueError:
        batches = []
    if not batches or min(batches) < 1:
        p.error(f"--batches must list positive integers, got {args.batches!r}")
    configure(threads=1)
    import jax
    import numpy as np

    import dynamics
    import jlwpr
    from benchmarks.timing import compile_clock, machine

    X, Y = dynamics.sum_of_sines_stream(dynamics.puma560(), args.samples, seed=0)
    Y = Y[:, :1]
    state = jlwpr.init(18, 1, capacity_limit=args.capacity, init_D=args.init_d, w_gen=0.2,
                       init_alpha=50.0, norm_in=X.std(0), norm_out=Y.std(0))
    t = time.perf_counter()
    state, _ = jax.block_until_ready(jlwpr.fit(state, X, Y))
    fit_s = time.perf_counter() - t
    n_rfs = int(jlwpr.num_rfs(state)[0])
    store_bytes = sum(a.nbytes for a in jax.tree_util.tree_leaves(state.store))

    def call(Q):
        return jax.block_until_ready(jlwpr.predict(state, Q, conf=args.conf).mean)

    rows = []
    for B in batches:
        Q = np.resize(X, (B, 18))
        with compile_clock() as clock, PeakRSS() as mem:
            t = time.perf_counter()
            call(Q)
            first = time.perf_counter() - t
        t = time.perf_counter()
        call(Q)
        again = time.perf_counter() - t
        rows.append(dict(batch=B, first_s=first, compile_s=clock.compile_s, again_s=again,
                         per_query_us=1e6 * again / B, peak_rss_above_mb=mem.above_mb))
        print(f"batch {B:6d}: first call {first:6.2f} s (compiling {clock.compile_s:5.2f} s), "
              f"again {again:6.2f} s ({1e6 * again / B:7.1f} us per query), resident memory "
              f"+{mem.above_mb if mem.above_mb is not None else float('nan'):.0f} MB at most",
              flush=True)
    cfg = state.config
    out = dict(
        samples=args.samples, init_D=args.init_d, capacity_limit=args.capacity,
        conf=args.conf, fit_s=fit_s, n_rfs=n_rfs,
        sizes=dict(capacity=cfg.capacity, max_reg=cfg.max_reg, active_size=cfg.top_k),
        bytes_per_slot=store_bytes / cfg.capacity, bytes_per_rf=store_bytes / max(n_rfs, 1),
        store_mb=store_bytes / 1e6, batches=rows, machine=machine(),
    )
    print(f"model: {n_rfs} RFs in {cfg.capacity} slots (fit of {args.samples} samples in "
          f"{fit_s:.0f} s); store {store_bytes / 1e6:.1f} MB, {out['bytes_per_slot']:.0f} bytes "
          f"per slot, {out['bytes_per_rf']:.0f} per live RF")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
