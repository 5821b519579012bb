"""Prior-knowledge LWPR on the Puma 560: the cost of creating prior RFs, and nMSE over time.

1. The cost of a `PriorLearner.predict` that creates prior-initialised RFs (one per output: the
   prior, its 6x18 Jacobian and six RF writes) against one that does not (plain prediction).
2. Test nMSE over time on a time-ordered sum-of-sines stream of the true robot, learning with
   the +10 % model as prior: ``none``, ``gravity`` and ``full`` (Taylor RFs, the paper), and the
   ``full`` prior as a mean function (residual mode). Test points interleave the training ones.

Prints tables and writes JSON (default ``benchmarks/results_prior.json``). Usage::

    python -m benchmarks.bench_prior [--quick] [--out PATH]
"""

from __future__ import annotations

import argparse
import json

from dynamics.runtime import configure

configure()

import jax  # noqa: E402
import numpy as np  # noqa: E402

import dynamics  # noqa: E402
import jlwpr  # noqa: E402
from benchmarks.timing import machine, timed  # noqa: E402

LEARNER = dict(capacity_limit=1024, reg_limit=2, active_limit=32, init_D=2.0, w_gen=0.2, init_alpha=10.0)
KAPPA = 10.0


def bench_creation(model, norm):
    base = jlwpr.lwpr(18, 6, norm_in=norm, kappa=KAPPA, **LEARNER)
    learner = jlwpr.with_prior(base, dynamics.make_prior(model, "full"))
    empty = learner.init()
    x = np.asarray(dynamics.sum_of_sines_stream(dynamics.puma560(), 1)[0][0])
    creating = timed(learner.predict, empty, x, repeat=200, stat="median")
    with_rf = creating.result[0]
    reusing = timed(learner.predict, with_rf, x, repeat=200, stat="median")
    plain = timed(lambda s, x: jlwpr.predict(s, x).mean, with_rf, x, repeat=200, stat="median")
    rows = dict(
        creating_us=1e6 * creating.steady_s,
        not_creating_us=1e6 * reusing.steady_s,
        plain_predict_us=1e6 * plain.steady_s,
        compile_s=creating.compile_s,
    )
    print("prediction that creates 6 prior RFs: {creating_us:8.1f} us".format(**rows))
    print("prediction that creates none:        {not_creating_us:8.1f} us".format(**rows))
    print("plain jlwpr.predict (no prior):      {plain_predict_us:8.1f} us".format(**rows))
    return rows


def nmse(learner, state, X, Y):
    run = jax.jit(lambda s, xs: jax.lax.scan(lambda c, x: learner.predict(c, x), s, xs)[1])
    # a traced prediction that creates RFs cannot grow the model: it runs at the ceilings
    return np.mean((np.asarray(run(jlwpr.growth.at_limits(state), X).mean) - Y) ** 2, 0) / Y.var(0)


def bench_learning(robot, model, n, checkpoints, norm):
    X, Y = dynamics.sum_of_sines_stream(robot, 2 * n, seed=0)
    Xtr, Ytr, Xte, Yte = X[::2], Y[::2], X[1::2], Y[1::2]
    runs = {
        "none": (None, "taylor"),
        "gravity": (dynamics.make_prior(model, "gravity"), "taylor"),
        "full": (dynamics.make_prior(model, "full"), "taylor"),
        "full, residual": (dynamics.make_prior(model, "full"), "residual"),
    }
    bounds = np.linspace(0, n, checkpoints + 1).astype(int)
    out = {}
    for name, (prior, mode) in runs.items():
        base = jlwpr.lwpr(18, 6, norm_in=norm, kappa=KAPPA, **LEARNER)
        learner = jlwpr.with_prior(base, prior, mode=mode)
        state = learner.init()
        curve, wall, compile_s = [], 0.0, 0.0
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
            if lo == 0:
                curve.append(dict(samples=0, nmse=nmse(learner, state, Xte, Yte).tolist(), rfs=0))
            run = timed(learner.fit, state, Xtr[lo:hi], Ytr[lo:hi], repeat=0)  # one call, timed
            state, wall, compile_s = run.result[0], wall + run.first_s, compile_s + run.compile_s
            e = nmse(learner, state, Xte, Yte)
            curve.append(
                dict(
                    samples=int(hi), nmse=e.tolist(), rfs=np.asarray(jlwpr.num_rfs(state)).tolist()
                )
            )
        out[name] = dict(curve=curve, train_wall_s=wall, train_compile_s=compile_s)
        print(f"\n{name}: (training wall time {wall:.1f} s, {compile_s:.1f} s of it compiling)")
        print("  samples  mean nMSE   per joint")
        for c in curve:
            print(f"  {c['samples']:7d}  {np.mean(c['nmse']):8.4f}   {np.round(c['nmse'], 4)}")
    prior_err = np.mean(
        (np.asarray(jax.vmap(dynamics.make_prior(model, "full"))(Xte)) - Yte) ** 2, 0
    )
    out["full prior alone"] = (prior_err / Yte.var(0)).tolist()
    print(f"\nthe +10 % full model alone: mean nMSE {np.mean(out['full prior alone']):.4f}")
    return out


def run(quick: bool) -> dict:
    """All figures of this benchmark (also run by ``bench_lwpr.py --prior``)."""
    robot = dynamics.puma560()
    model = dynamics.perturb(robot, scale=1.1)
    n = 3000 if quick else 20000
    norm = dynamics.sum_of_sines_stream(robot, 2 * n, seed=0)[0].std(0)
    return dict(
        settings=dict(LEARNER, kappa=KAPPA, stream_samples=n, rate_hz=100.0, norm_in="stream std"),
        creation=bench_creation(model, norm),
        learning=bench_learning(robot, model, n, 3 if quick else 5, norm),
        machine=machine(),
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a shorter stream")
    ap.add_argument("--out", default="benchmarks/results_prior.json")
    args = ap.parse_args(argv)
    results = run(args.quick)
    with open(args.out, "w") as f:
        json.dump(results, f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
