"""The all-slot passes of the closed loop's learner, alone: time per configuration and its bytes.

Usage::

    python -m benchmarks.bench_slot_pass [--sizes 1,8,64] [--capacity 1024] [--active-size 8]
                                         [--threads 1] [--queries 50]
                                         [--out benchmarks/results_slot_pass.json]

Every control step of the LWPR controller predicts at x* over all RF slots of its store and
updates at x (the experiment's learner: 6 outputs x ``--capacity`` slots, by default the
closed loop's starting size ``LOOP_CAPACITY``, 1,024; 16,384 is the sweeps' ceiling; 18-D
inputs, diagonal metric, cached linear models, float64, every slot live). This script times,
through the public API and under ``jax.vmap`` over C stores (C = 1: one closed loop; C = 64:
a sweep's batch), as a ``lax.scan`` over ``--queries`` inputs inside one call (so no dispatch
is timed):

- ``predict``: `jlwpr.predict` at one input, the pass over every slot's c, D and linear model;
- ``update``: `jlwpr.update` at one input (its distance pass over every slot's c and D, then
  the work on the active set);
- ``select``: the update's active set alone (the same distance pass, then the choice of the
  ``--active-size`` entries per output: the two most active and the others above 0.001);
- ``stream``: sums over the blocks the prediction reads (c, D, lin), the time to read them.

Per pass it prints µs per configuration and query, ns per slot and the bytes per second it
reaches over the blocks named, and writes them as JSON. Compile time is reported apart
(`benchmarks.timing`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from dynamics.runtime import configure


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", default="1,8,64")
    ap.add_argument("--capacity", type=int, default=None,
                    help="slots per output (default: the closed loop's LOOP_CAPACITY)")
    ap.add_argument("--active-size", type=int, default=None,
                    help="active set per output (default: the closed loop's learner's)")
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

    import jlwpr
    from benchmarks.timing import machine, timed
    from jlwpr._src.active import find_active
    from sweeps.settings import LOOP_CAPACITY, InputError, Settings, init_lwpr

    capacity = LOOP_CAPACITY if args.capacity is None else args.capacity
    try:
        settings = Settings(capacity=capacity, **({} if args.active_size is None
                                                  else dict(active_size=args.active_size)))
    except InputError as e:
        ap.error(str(e))
    # the active set in one vectorised block, as under vmap (a traced `fit`, docs/growth.md)
    state = jlwpr.growth.resize(init_lwpr(settings, np.ones(18), np.ones(6)), capacity=capacity,
                         active_block=0)
    cfg = state.config
    K, N = cfg.capacity, cfg.n_in
    S = cfg.n_out * K
    rng = np.random.default_rng(0)
    rfs = state.rfs
    D = jnp.asarray(rng.uniform(0.5, 2.0, size=rfs.D.shape))
    state = state.with_rfs(rfs._replace(  # every slot live, with a random centre and metric
        active=jnp.ones_like(rfs.active), trustworthy=jnp.ones_like(rfs.trustworthy),
        c=jnp.asarray(rng.normal(size=rfs.c.shape)), D=D, M=jnp.sqrt(D),
        beta0=jnp.asarray(rng.normal(size=rfs.beta0.shape)),
    ))
    assert np.all(np.asarray(jlwpr.num_rfs(state)) == K)
    y0 = jnp.zeros(cfg.n_out)

    def block_bytes(blocks):
        return sum(getattr(state.store, b).shape[-1] for b in blocks) * S * 8

    passes = {  # name: (pass at one model, the store blocks it reads over every slot)
        "predict": (lambda st, x: jlwpr.predict(st, x).mean, ("c", "D", "lin")),
        "update": (lambda st, x: jlwpr.update(st, x, y0)[1], ("c", "D")),
        "select": (lambda st, x: find_active(st.config, st.params, st.store, x, True, None,
                                             None)[0], ("c", "D")),
        "stream": (lambda st, x: jnp.sum(st.store.c + x[0]) + jnp.sum(st.store.D + x[1])
                   + jnp.sum(st.store.lin + x[2]), ("c", "D", "lin")),
    }
    results = []
    for C in (int(v) for v in args.sizes.split(",")):
        batch = jax.tree_util.tree_map(lambda a, C=C: jnp.broadcast_to(a, (C,) + a.shape).copy(),
                                       state)
        X = jnp.asarray(rng.normal(size=(args.queries, C, N)))
        for name, (fn, blocks) in passes.items():
            body = jax.vmap(fn)

            def run(st, X, body=body):
                def step(acc, x):
                    out = body(st, x)
                    return acc + sum(jnp.sum(jnp.where(jnp.isfinite(o), o, 0.0))
                                     for o in jax.tree_util.tree_leaves(out)), None
                return jax.lax.scan(step, jnp.zeros(()), X)[0]

            t = timed(jax.jit(run), batch, X, repeat=args.repeat)
            us = t.steady_s / args.queries / C * 1e6
            nbytes = block_bytes(blocks)
            r = dict(configs=C, **{"pass": name}, us_per_config=us, ns_per_slot=us * 1e3 / S,
                     bytes_per_config=nbytes, gb_per_s=nbytes / us / 1e3, compile_s=t.compile_s)
            results.append(r)
            print(f"C={C:3d} {name:<8} {us:8.1f} us/config  {r['ns_per_slot']:6.1f} ns/slot  "
                  f"{r['gb_per_s']:5.1f} GB/s of {nbytes / 1e6:.2f} MB  "
                  f"(compile {t.compile_s:.1f} s)", flush=True)
    info = dict(capacity=K, slots=S, active_size=cfg.top_k, n_in=N, threads=args.threads,
                queries=args.queries,
                **machine(), results=results)
    with open(args.out, "w") as f:
        json.dump(info, f, indent=1)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
