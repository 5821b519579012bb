"""Benchmarks of jlwpr: accuracy, RF counts and throughput on the cross function and on an 18-D
Puma 560 inverse-dynamics stream (time-ordered sum-of-sines joint trajectories).

Usage::

    python -m benchmarks.bench_lwpr [--quick] [--cpu-devices N] [--linear-cache] [--dtype float64]
                                    [--default-sizes] [--out benchmarks/results_lwpr.json]

The CPU is split into ``--cpu-devices`` host devices (default: one per core); the single-model
figures run on the first, and the six outputs are also fitted split over all of them
(`jlwpr.parallel.fit_parallel`). `fit` runs as a user calls it (eager: the model grows between compiled
chunks, the sizes given are ceilings); its figures are those of a second call on the same stream
(the first call's seconds and the part of them spent compiling are reported apart), and one
six-output figure is `fit` under `jax.jit` (one scan at the ceilings). ``--default-sizes``
drops the ceilings (the library's defaults: the model grows as it needs, no `jit` figure) and
``--dtype`` sets the learners' dtype (float32 by default). Prints the figures and
writes them as JSON (`benchmarks.timing`: compile time apart from run time).
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

if "--single-thread" in sys.argv:  # must precede the first import of jax
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "")
        + " --xla_cpu_multi_thread_eigen=false"
    )

from dynamics.runtime import configure, host_devices  # noqa: E402


def _cpu_devices(argv) -> int:
    """``--cpu-devices N`` (default: one per core), read before JAX starts."""
    for i, a in enumerate(argv):
        if a.startswith("--cpu-devices"):
            return int(a.partition("=")[2] or argv[i + 1])
    return os.cpu_count() or 1


host_devices(_cpu_devices(sys.argv))  # the outputs split over host devices (fit_parallel)
configure()  # float64 for the dynamics oracle, and the recommended XLA CPU flag (README)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import jlwpr  # noqa: E402
from benchmarks.timing import compiled, machine, timed  # noqa: E402

DTYPE = jnp.float32  #: the learners' dtype (``--dtype``)


# ----------------------------------------------------------------------------------------------
# data


def cross(X):
    x1, x2 = X[..., 0], X[..., 1]
    return np.maximum.reduce(
        [np.exp(-10 * x1**2), np.exp(-50 * x2**2), 1.25 * np.exp(-5 * (x1**2 + x2**2))]
    )


def puma_stream(n: int, seed: int = 0, rate_hz: float = 100.0, n_sines: int = 4):
    """The 18-D Puma 560 stream: `dynamics.sum_of_sines_stream` of the nominal robot, (n, 18), (n, 6)."""
    import dynamics

    return dynamics.sum_of_sines_stream(
        dynamics.puma560(), n, seed=seed, rate_hz=rate_hz, n_sines=n_sines
    )


# ----------------------------------------------------------------------------------------------
# benchmarks


def bench_cross(quick: bool):
    """Config B of docs/algorithm.md §7 (example_c/cross.c): 20k fresh points.

    5 seeds (2 with --quick).
    """
    seeds = range(2 if quick else 5)
    g = np.linspace(-1, 1, 41)
    G = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    YT = cross(G)
    res = dict(nmse=[], n_rfs=[])
    s0 = jlwpr.init(
        2, 1, capacity_limit=128, active_limit=16, dtype=DTYPE, init_D=50.0, init_alpha=250.0, w_gen=0.2
    )
    for sd in seeds:
        rng = np.random.default_rng(sd)
        X = rng.uniform(-1, 1, (20000, 2))
        Y = cross(X) + rng.uniform(-0.05, 0.05, 20000)
        fit = timed(jlwpr.fit, s0, jnp.asarray(X, DTYPE), jnp.asarray(Y, DTYPE), repeat=1)
        s, t = fit.result[0], fit.steady_s
        pred = timed(lambda s, G: jlwpr.predict(s, G).mean, s, jnp.asarray(G, DTYPE), repeat=3)
        p, pt = pred.result, pred.steady_s
        pct = timed(
            lambda s, G: jlwpr.predict(s, G, conf=True), s, jnp.asarray(G, DTYPE), repeat=3
        ).steady_s
        res["nmse"].append(float(np.mean((YT - np.asarray(p)[:, 0]) ** 2) / np.var(YT)))
        res["n_rfs"].append(int(jlwpr.num_rfs(s)[0]))
        res.setdefault("fit_updates_per_s", []).append(20000 / t)
        res.setdefault("predict_per_s", []).append(len(G) / pt)
        res.setdefault("predict_conf_per_s", []).append(len(G) / pct)
        res.setdefault("fit_compile_s", fit.compile_s)
    return {k: (float(np.mean(v)) if isinstance(v, list) else v) for k, v in res.items()} | {
        "nmse_sd": float(np.std(res["nmse"])),
        "n_rfs_sd": float(np.std(res["n_rfs"])),
        "reference": {"nmse": "0.023 ± 0.002", "n_rfs": "56 ± 2.8", "updates_per_s": 0.65e6},
    }


def bench_puma(
    n_train: int, quick: bool, capacity: int, max_reg: int, active_size: int,
    linear_cache: bool = False,
):
    """The 18-D Puma stream: accuracy per output, RF counts, throughput (1 and 6 outputs)."""
    n_total = n_train + n_train // 10
    X, Y = puma_stream(n_total)
    test = np.zeros(n_total, bool)
    test[10::11] = True  # every 11th sample held out (time-interleaved test set)
    Xtr, Ytr, Xte, Yte = X[~test][:n_train], Y[~test][:n_train], X[test], Y[test]
    norm_in = Xtr.std(0)
    norm_out = Ytr.std(0)
    out = dict(
        n_train=int(len(Xtr)),
        n_test=int(len(Xte)),
        capacity=capacity,
        max_reg=max_reg,
        active_size=active_size,
        linear_cache=linear_cache,
        init_D=0.25,
        w_gen=0.1,
        dtype=jnp.dtype(DTYPE).name,
    )
    hyper = dict(
        init_D=0.25, init_alpha=250.0, w_gen=0.1, norm_in=norm_in, linear_cache=linear_cache
    )

    # six outputs in one model: `fit` as a user calls it (eager, growing between compiled
    # chunks); the first call's compilations apart, then a second call of the same stream
    s6 = jlwpr.init(
        18,
        6,
        capacity_limit=capacity,
        reg_limit=max_reg,
        active_limit=active_size,
        dtype=DTYPE,
        norm_out=norm_out,
        **hyper,
    )
    Xj, Yj = jnp.asarray(Xtr, DTYPE), jnp.asarray(Ytr, DTYPE)
    run = timed(jlwpr.fit, s6, Xj, Yj, repeat=1)
    s6f = run.result[0]
    out["fit6_first_s"], out["fit6_compile_s"] = run.first_s, run.compile_s
    out["fit6_samples_per_s"] = n_train / run.steady_s
    P = np.asarray(jlwpr.predict(s6f, jnp.asarray(Xte, DTYPE)).mean, np.float64)
    out["nmse_per_output"] = (np.mean((P - Yte) ** 2, 0) / np.var(Yte, 0)).tolist()
    out["n_rfs_per_output"] = np.asarray(jlwpr.num_rfs(s6f)).tolist()
    out["n_refused"] = np.asarray(s6f.n_refused).tolist()
    out["n_saturated"] = np.asarray(s6f.n_saturated).tolist()
    out["n_capped"] = np.asarray(s6f.n_capped).tolist()
    out["n_reg_mean"] = float(np.asarray(s6f.rfs.n_reg)[np.asarray(s6f.rfs.active)].mean())
    out["sizes"] = {k: getattr(s6f.config, k)
                    for k in ("capacity", "max_reg", "active_size", "search_size")}
    if capacity is not None:  # the same under jit: one scan at the ceilings, the active set
        # in one block (what a vmapped run does)
        c, out["fit6_jit_compile_s"] = compiled(jlwpr.fit, s6, Xj, Yj)
        out["fit6_jit_samples_per_s"] = n_train / timed(c, s6, Xj, Yj, repeat=0).first_s
    pf = jax.jit(lambda s, x: jlwpr.predict(s, x).mean)
    Xte_j = jnp.asarray(Xte, DTYPE)
    tp = timed(pf, s6f, Xte_j, repeat=2).steady_s
    out["predict6_per_s_batched"] = len(Xte) / tp
    if jax.device_count() > 1:  # the six outputs split over the host devices, one group each
        par = timed(jlwpr.parallel.fit_parallel, s6, Xj, Yj, repeat=1)
        sp, tpar = par.result[0], par.steady_s
        out["fit6_parallel_devices"] = jlwpr.parallel.groups_for(6, jax.device_count())
        out["fit6_parallel_first_s"] = par.first_s
        out["fit6_parallel_compile_s"] = par.compile_s
        out["fit6_parallel_samples_per_s"] = n_train / tpar
        Pp = np.asarray(jlwpr.predict(sp, jnp.asarray(Xte, DTYPE)).mean, np.float64)
        out["fit6_parallel_max_abs_diff"] = float(np.max(np.abs(Pp - P)))

    # one output (joint 1), the target of >= 30,000 updates/s at ~700 RFs
    s1 = jlwpr.init(
        18,
        1,
        capacity_limit=capacity,
        reg_limit=max_reg,
        active_limit=active_size,
        dtype=DTYPE,
        norm_out=norm_out[:1],
        **hyper,
    )
    Y1 = Yj[:, :1]
    run = timed(jlwpr.fit, s1, Xj, Y1, repeat=1)
    s1f = run.result[0]
    out["fit1_first_s"], out["fit1_compile_s"] = run.first_s, run.compile_s
    out["fit1_updates_per_s"] = n_train / run.steady_s
    out["fit1_n_rfs"] = int(jlwpr.num_rfs(s1f)[0])
    out["fit1_sizes"] = {k: getattr(s1f.config, k) for k in ("capacity", "max_reg", "active_size")}
    out["fit1_saturated_capped"] = [int(s1f.n_saturated[0]), int(s1f.n_capped[0])]
    # steady state: the last 5000 samples again, to the trained model (its first call compiles
    # what the trained sizes need; the fastest of three after it)
    m = min(5000, n_train)
    tr = timed(jlwpr.fit, s1f, Xj[-m:], Y1[-m:], repeat=3).steady_s
    out["fit1_steady_updates_per_s"] = m / tr
    tp1 = timed(pf, s1f, Xte_j, repeat=2).steady_s
    out["predict1_per_s_batched"] = len(Xte) / tp1

    # per-call update / predict (a Python loop over the eager calls, one sample each, given
    # as a controller has it: a row of a host array)
    k = 200 if quick else 1000
    Xh, Y1h, Xte_h = np.asarray(Xj), np.asarray(Y1), np.asarray(Xte_j)

    def updates(s):
        for i in range(k):
            s, _ = jlwpr.update(s, Xh[i], Y1h[i])
        return s

    def predictions(s):
        return [jlwpr.predict(s, Xte_h[i]).mean for i in range(k)]

    out["update1_per_call_per_s"] = k / timed(updates, s1f, repeat=1).steady_s
    out["predict1_per_call_per_s"] = k / timed(predictions, s1f, repeat=1).steady_s

    # vmapped learners (one output each, different init_D), shorter stream
    mv = 2000
    # under jit a model keeps its sizes: the ceilings (4 directions, 32 active by default)
    reg_v, act_v = max_reg or 4, active_size or 32
    for B in (8, 64):
        ps = [
            jlwpr.make_params(
                18,
                1,
                dtype=DTYPE,
                init_D=0.25 * (1 + 0.05 * i),
                init_alpha=250.0,
                w_gen=0.1,
                norm_in=norm_in,
                norm_out=norm_out[:1],
            )
            for i in range(B)
        ]
        Pb = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *ps)
        cap_v = 256

        def run(p, X=Xj[:mv], Y=Y1[:mv], cap_v=cap_v):
            st = jlwpr.init(18, 1, capacity_limit=cap_v, reg_limit=reg_v, active_limit=act_v, params=p)
            return jlwpr.fit(st, X, Y)

        fv = jax.jit(jax.vmap(run))
        cv, out[f"vmap{B}_compile_s"] = compiled(fv, Pb)
        run = timed(cv, Pb, repeat=0)  # one call, timed
        sv, dt = run.result[0], run.first_s
        out[f"vmap{B}_updates_per_s_total"] = B * mv / dt
        out[f"vmap{B}_n_rfs_mean"] = float(np.mean(np.asarray(jlwpr.num_rfs(sv))))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes (10,000 Puma samples; most of the time compiles)")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results_lwpr.json"))
    ap.add_argument("--n-train", type=int, default=None)
    ap.add_argument("--capacity", type=int, default=1024)
    ap.add_argument("--max-reg", type=int, default=4)
    ap.add_argument("--active-size", type=int, default=32)
    ap.add_argument("--skip-cross", action="store_true")
    ap.add_argument("--linear-cache", action="store_true",
                    help="the 18-D models with init(linear_cache=True)")
    ap.add_argument("--skip-puma", action="store_true")
    ap.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                    help="the learners' dtype (the dynamics are float64 either way)")
    ap.add_argument("--default-sizes", action="store_true",
                    help="no size ceilings (the library's defaults) instead of --capacity, "
                         "--max-reg, --active-size")
    ap.add_argument(
        "--prior", action="store_true", help="also the prior-knowledge figures (bench_prior.py)"
    )
    ap.add_argument(
        "--single-thread", action="store_true", help="single-threaded XLA CPU (shared machines)"
    )
    ap.add_argument(
        "--cpu-devices", type=int, default=None,
        help="host devices for the six outputs split over cores (default: one per core)",
    )
    a = ap.parse_args(argv)
    global DTYPE
    DTYPE = jnp.dtype(a.dtype).type
    if a.default_sizes:
        a.capacity = a.max_reg = a.active_size = None
    n_train = a.n_train or (10_000 if a.quick else 50_000)
    res = dict(
        machine=machine(),
        quick=a.quick,
        single_thread=a.single_thread,
        devices=jax.device_count(),
        load_average_before=os.getloadavg(),
    )
    if not a.skip_cross:
        res["cross_B"] = bench_cross(a.quick)
        print(json.dumps({"cross_B": res["cross_B"]}, indent=1))
    if not a.skip_puma:
        res["puma18"] = bench_puma(
            n_train, a.quick, a.capacity, a.max_reg, a.active_size, a.linear_cache
        )
        print(json.dumps({"puma18": res["puma18"]}, indent=1))
    if a.prior:
        from benchmarks import bench_prior

        res["prior"] = bench_prior.run(a.quick)
    res["load_average_after"] = os.getloadavg()
    with open(a.out, "w") as f:
        json.dump(res, f, indent=1)
    print("wrote", a.out)


if __name__ == "__main__":
    main()
