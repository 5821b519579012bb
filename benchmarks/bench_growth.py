"""Throughput of `jlwpr.fit` with the library's default sizes on the 18-D Puma 560 stream.

Usage::

    python -m benchmarks.bench_growth [--samples 48000] [--outputs 6] [--init-d 0.25]
                                       [--capacity 1500] [--no-search] [--hold-out 11]
                                       [--compilation-cache DIR] [--out FILE.json]

The learner is the one of ``docs/growth.md``'s measurements: ``init(18, n_out, capacity_limit=1500,
init_D=0.25, w_gen=0.2, init_alpha=50, norm_in=std, norm_out=std)``, float64, one thread,
trained on the stream without every ``--hold-out``-th sample (11), on which it is tested;
``--hold-out 0`` trains on every sample (one ``fit`` over the whole stream, a different model:
``docs/speed_lwpr.md``, "Accuracy on the Puma stream") and reports the
nMSE on every 11th one, in-sample.
``--init-d`` sets init_D (larger: narrower RFs, more of them), ``--capacity`` the ceiling of
RFs per output, ``--no-search`` switches the search for the active set off,
``--compilation-cache`` keeps the compiled programs in JAX's persistent cache there (a second
run reads them back: its first pass shows what is left of the compilation). It
prints the wall time of the first pass from an empty model (compilations and growth included;
the seconds spent compiling apart), the rate of the same pass run again from the empty model
with its programs compiled (one ``fit`` over the stream, as the reference library is timed),
its RFs, refusals and sizes, then the rate of a second pass over the same
stream (a model that goes on creating RFs, compiling the sizes it grows to: its own RFs,
refusals and sizes are printed too), its counters, the nMSE of every 11th sample (held out), the store's bytes per slot and the
time of one batched prediction of 10,000 queries (first call and again). The same script runs unchanged on
code from before growing sizes (``PYTHONPATH=<old checkout>``), for the side-by-side figure.
"""

from __future__ import annotations

import argparse
import json

from dynamics.runtime import configure


def _search_info(before, after) -> dict:
    """The search's candidates per output at the end (0: off) and its steps that read all
    slots in between (the counters carry over a change of sizes)."""
    if not hasattr(after, "search"):  # code from before the search
        return dict(size=0, full_reads=0)
    return dict(size=after.config.search_size if after.config.uses_search else 0,
                full_reads=int(after.search.n_full) - int(before.search.n_full))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--samples", type=int, default=48000)
    p.add_argument("--outputs", type=int, default=6, choices=range(1, 7))
    p.add_argument("--init-d", type=float, default=0.25)
    p.add_argument("--capacity", type=int, default=1500)
    p.add_argument("--no-search", action="store_true")
    p.add_argument("--hold-out", type=int, default=11,
                   help="test on every K-th sample, train on the others (0: train on all)")
    p.add_argument("--compilation-cache", default=None, metavar="DIR",
                   help="JAX's persistent compilation cache in DIR (default: off)")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)
    if args.hold_out < 0 or args.hold_out == 1:
        p.error(f"--hold-out must be 0 or >= 2, got {args.hold_out}")
    configure(threads=1, compilation_cache=args.compilation_cache)
    import jax
    import numpy as np

    import dynamics
    import jlwpr
    from benchmarks.timing import timed

    X, Y = dynamics.sum_of_sines_stream(dynamics.puma560(), args.samples, seed=0)
    Y = Y[:, : args.outputs]
    test = np.zeros(len(X), bool)
    test[:: args.hold_out or 11] = True
    train = ~test if args.hold_out else np.ones_like(test)
    Xtr, Ytr = X[train], Y[train]
    state = jlwpr.init(18, args.outputs, capacity_limit=args.capacity, init_D=args.init_d, w_gen=0.2,
                       init_alpha=50.0, norm_in=X.std(0), norm_out=Y.std(0))
    if args.no_search:
        state = jlwpr.growth.resize(state, search_size=0)
    # the first pass, from the empty model, twice: with its compilations, then compiled
    run = timed(jlwpr.fit, state, Xtr, Ytr, repeat=1)
    (state, _), first, first_compile = run.result, run.first_s, run.compile_s
    first_again = run.steady_s
    run = timed(jlwpr.fit, state, Xtr, Ytr, repeat=0)  # a second pass, from the trained model
    again, steady, steady_compile = run.result[0], run.first_s, run.compile_s
    pred = np.asarray(jlwpr.predict(state, X[test]).mean)
    nmse = np.mean((pred - Y[test]) ** 2, 0) / Y[test].var(0)
    queries = np.resize(X, (10000, 18))
    run = timed(lambda s, q: jlwpr.predict(s, q).mean, state, queries, repeat=1)
    predict_first, predict_again = run.first_s, run.steady_s
    cfg = again.config
    store_bytes = sum(a.nbytes for a in jax.tree_util.tree_leaves(state.store))
    out = dict(
        samples=int(len(Xtr)),
        outputs=args.outputs,
        init_D=args.init_d,
        capacity_limit=args.capacity,
        hold_out=args.hold_out,
        first_pass_s=first,
        first_pass_compile_s=first_compile,
        first_pass_per_s=len(Xtr) / first,
        first_pass_again_s=first_again,
        first_pass_run_per_s=len(Xtr) / first_again,
        steady_per_s=len(Xtr) / steady,
        second_pass_compile_s=steady_compile,
        first_pass_sizes=dict(capacity=state.config.capacity, max_reg=state.config.max_reg,
                              active_size=state.config.top_k),
        sizes=dict(capacity=cfg.capacity, max_reg=cfg.max_reg, active_size=cfg.top_k),
        search=_search_info(state, again),
        n_rfs=np.asarray(jlwpr.num_rfs(state)).tolist(),
        n_refused=np.asarray(state.n_refused).tolist(),
        second_pass_n_rfs=np.asarray(jlwpr.num_rfs(again)).tolist(),
        second_pass_n_refused=np.asarray(again.n_refused).tolist(),
        n_saturated=np.asarray(state.n_saturated).tolist(),
        test_nmse=nmse.round(4).tolist(),
        nmse_in_sample=not args.hold_out,
        bytes_per_slot=store_bytes / (args.outputs * state.config.capacity),
        predict_10000_first_s=predict_first,
        predict_10000_again_s=predict_again,
        jax=jax.__version__,
    )
    print(f"{args.outputs} output(s), {len(Xtr)} samples: first pass {first:.1f} s "
          f"({out['first_pass_per_s']:.0f}/s incl. {first_compile:.1f} s compiling; "
          f"{out['first_pass_run_per_s']:.0f}/s run again, compiled), RFs {out['n_rfs']}, refused {out['n_refused']}, "
          f"sizes {out['first_pass_sizes']}; "
          f"second pass {out['steady_per_s']:.0f} samples/s, RFs {out['second_pass_n_rfs']}, refused "
          f"{out['second_pass_n_refused']}; sizes at its end {out['sizes']}; search {out['search']}; "
          f"saturated {out['n_saturated']}; {'in-sample' if not args.hold_out else 'test'} nMSE {out['test_nmse']}; "
          f"{out['bytes_per_slot']:.0f} bytes per slot; predict 10,000 queries: "
          f"{predict_first:.1f} s (with compilation), {predict_again:.1f} s again")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
