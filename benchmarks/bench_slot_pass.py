"""The all-slot passes of the closed loop's learner, alone: time per configuration and its bytes.

Usage::

    python benchmarks/bench_slot_pass.py [--sizes 1,8,64] [--threads 1] [--queries 50]
                                         [--out benchmarks/results_slot_pass.json]

Every control step of the LWPR controller makes two passes over all RF slots of its store (the
experiment's learner: 6 outputs x 400 slots, 18-D inputs, diagonal metric, float64, every slot
live): the prediction at x* (`predict.slot_sums`: q_min, Σw, Σwŷ from the c, D and lin blocks)
and the update's distances at x (`state.store_distances`: the c and D blocks). This script times
each under ``jax.vmap`` over C stores (C = 1: one closed loop; C = 64: a sweep's batch), as a
``lax.scan`` over ``--queries`` inputs inside one call (so no dispatch is timed), against two
references over the same stores:

- ``stream``: sums over the blocks the prediction reads (c, D, lin), the time to read them;
- ``q_colmajor``: the distance pass on feature-major copies of c and D, (N, slots), whose loads
  are contiguous over the slots (SIMD); the library's row-major blocks load one slot at a time.

Per pass it prints µs per configuration and query, ns per slot and the bytes per second it
reaches, and writes them as JSON. Compile time is excluded (a warm-up call precedes the timing).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from dynamics.runtime import configure  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,8,64")
    ap.add_argument("--threads", type=int, default=1, help="XLA intra-op threads (NPROC)")
    ap.add_argument("--queries", type=int, default=50, help="inputs per timed call")
    ap.add_argument("--repeat", type=int, default=10, help="timed calls (the best is kept)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__),
                                                  "results_slot_pass.json"))
    args = ap.parse_args(argv)
    configure(threads=args.threads)
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jlwpr._src.predict import slot_sums
    from jlwpr._src.state import fields, store_distances
    from sweeps.settings import Settings, init_lwpr

    state = init_lwpr(Settings(), np.ones(18), np.ones(6))
    cfg = state.config
    S, N = cfg.n_out * cfg.capacity, cfg.n_in
    rng = np.random.default_rng(0)
    F = fields(cfg)
    i = np.asarray(state.store.i).copy()
    i[:, F.active.offset] = 1
    i[:, F.trustworthy.offset] = 1
    store = state.store._replace(
        c=jnp.asarray(rng.normal(size=(S, N))),
        D=jnp.asarray(rng.uniform(0.5, 2.0, size=(S, N))),
        lin=jnp.asarray(rng.normal(size=(S, N + 1))),
        i=jnp.asarray(i),
    )
    cutoff = jnp.zeros(())

    def q_colmajor(st, x):  # st.c, st.D feature-major: (N, slots)
        q = jnp.zeros_like(st.c[0])
        for n in range(N):
            dx = x[n] - st.c[n]
            q = q + st.D[n] * dx * dx
        return q.reshape(cfg.n_out, cfg.capacity)

    def feature_major(b):  # made outside the timed call
        return b._replace(c=jnp.swapaxes(b.c, 1, 2), D=jnp.swapaxes(b.D, 1, 2))

    def same(b):
        return b

    passes = {  # name: (pass at one store, blocks it reads, layout of the batch)
        "slot_sums": (lambda st, x: slot_sums(cfg, st, x, cutoff), ("c", "D", "lin"), same),
        "store_distances": (lambda st, x: store_distances(cfg, st, x), ("c", "D"), same),
        "stream": (lambda st, x: jnp.sum(st.c + x[0]) + jnp.sum(st.D + x[1])
                   + jnp.sum(st.lin + x[2]), ("c", "D", "lin"), same),
        "q_colmajor": (q_colmajor, ("c", "D"), feature_major),
    }
    results = []
    for C in (int(v) for v in args.sizes.split(",")):
        batch = jax.tree_util.tree_map(lambda a, C=C: jnp.broadcast_to(a, (C,) + a.shape).copy(),
                                       store)
        X = jnp.asarray(rng.normal(size=(args.queries, C, N)))
        for name, (fn, blocks, prepare) in passes.items():
            st, body = prepare(batch), jax.vmap(fn)

            def run(st, X, body=body):
                def step(acc, x):
                    out = body(st, x)
                    return acc + sum(jnp.sum(jnp.where(jnp.isfinite(o), o, 0.0))
                                     for o in jax.tree_util.tree_leaves(out)), None
                return jax.lax.scan(step, jnp.zeros(()), X)[0]

            f = jax.jit(run)
            jax.block_until_ready(f(st, X))
            ts = []
            for _ in range(args.repeat):
                t0 = time.perf_counter()
                jax.block_until_ready(f(st, X))
                ts.append(time.perf_counter() - t0)
            us = min(ts) / args.queries / C * 1e6
            nbytes = S * sum(getattr(store, b).shape[1] for b in blocks) * 8
            r = dict(configs=C, **{"pass": name}, us_per_config=us, ns_per_slot=us * 1e3 / S,
                     bytes_per_config=nbytes, gb_per_s=nbytes / us / 1e3)
            results.append(r)
            print(f"C={C:3d} {name:<16} {us:7.1f} us/config  {r['ns_per_slot']:5.1f} ns/slot  "
                  f"{r['gb_per_s']:5.1f} GB/s of {nbytes / 1e6:.2f} MB", flush=True)
    info = dict(slots=S, n_in=N, threads=args.threads, queries=args.queries,
                backend=jax.default_backend(), cpus=os.cpu_count(),
                python=platform.python_version(), jax=jax.__version__, results=results)
    with open(args.out, "w") as f:
        json.dump(info, f, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
