"""LWPR on real robot data: the SARCOS arm's inverse dynamics (figures: docs/speed_sarcos.md).

Usage::

    python -m benchmarks.bench_sarcos [--data PATH] [--passes 6] [--seeds 1] [--out FILE.json]

The data is the 4,449-row SARCOS test file (``docs/data.md``: where to get it): 21 inputs
(q, q̇, q̈ of a 7-DOF arm) and 7 torques. Per seed s: a fixed random split (seed s) into 3,559
training and 890 test rows, ``passes`` passes over the training rows (a new seeded permutation per
pass) into one 7-output model ``init(21, 7, capacity_limit=2048, init_D=0.5, w_gen=0.2, init_alpha=50,
norm_in=std, norm_out=std)`` (training stds), float64, one intra-op thread. It prints the test nMSE
per joint (MSE / variance of the test torque), RFs per output, the counters, and the training
rate: all passes, the first pass (compilation and growth included) and the later passes, with
the time JAX spent tracing and compiling counted apart.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess

from dynamics.runtime import configure

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DEFAULT_DATA = os.path.join(ROOT, "..", "shared", "data", "sarcos", "sarcos_inv_test.mat")
N_TRAIN = 3559


def code_version() -> str:
    """The checkout's commit, with "+dirty" when jlwpr/ has uncommitted changes ("" without git)."""
    try:
        git = ["git", "-C", ROOT]
        head = subprocess.run(git + ["rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(git + ["status", "--porcelain", "--", "jlwpr"],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""
    return head + ("+dirty" if dirty else "")


def run_seed(data, seed: int, passes: int) -> dict:
    import numpy as np

    import jlwpr
    from benchmarks.timing import timed

    rng = np.random.default_rng(seed)
    perm = rng.permutation(len(data))
    X, Y = data[:, :21], data[:, 21:28]
    Xtr, Ytr, Xte, Yte = X[perm[:N_TRAIN]], Y[perm[:N_TRAIN]], X[perm[N_TRAIN:]], Y[perm[N_TRAIN:]]
    state = jlwpr.init(21, 7, capacity_limit=2048, init_D=0.5, w_gen=0.2, init_alpha=50.0,
                       norm_in=Xtr.std(0), norm_out=Ytr.std(0))
    pass_s, pass_compile_s, curve = [], [], []
    for _ in range(passes):
        order = rng.permutation(N_TRAIN)
        run = timed(jlwpr.fit, state, Xtr[order], Ytr[order], repeat=0)  # one call, timed
        state, yp = run.result
        pass_s.append(run.first_s)
        pass_compile_s.append(run.compile_s)
        pred = np.asarray(jlwpr.predict(state, Xte).mean)
        curve.append((np.mean((pred - Yte) ** 2, 0) / Yte.var(0)).tolist())
    total, comp = sum(pass_s), sum(pass_compile_s)
    later = sum(pass_s[1:])
    cfg = state.config
    return dict(
        seed=seed,
        train_rows=N_TRAIN,
        test_rows=len(data) - N_TRAIN,
        passes=passes,
        test_nmse=curve[-1],
        mean_nmse=float(np.mean(curve[-1])),
        mean_nmse_per_pass=[float(np.mean(c)) for c in curve],
        n_rfs=np.asarray(jlwpr.num_rfs(state)).tolist(),
        n_refused=np.asarray(state.n_refused).tolist(),
        n_saturated=np.asarray(state.n_saturated).tolist(),
        n_capped=np.asarray(state.n_capped).tolist(),
        n_rejected=np.asarray(state.n_rejected).tolist(),
        n_skipped=int(state.n_skipped),
        sizes=dict(capacity=cfg.capacity, max_reg=cfg.max_reg, active_size=cfg.top_k),
        pass_s=pass_s,
        pass_compile_s=pass_compile_s,
        train_s=total,
        compile_s=comp,
        samples_per_s=passes * N_TRAIN / total,
        first_pass_per_s=N_TRAIN / pass_s[0],
        later_passes_per_s=(passes - 1) * N_TRAIN / later if passes > 1 else None,
        steady_per_s=passes * N_TRAIN / (total - comp),
    )


def main(argv=None) -> dict | None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", default=DEFAULT_DATA, help="sarcos_inv_test.mat")
    p.add_argument("--passes", type=int, default=6)
    p.add_argument("--seeds", type=int, default=1, help="split and shuffle seeds 0..N-1")
    p.add_argument("--out", default=None, help="write the figures as JSON here")
    args = p.parse_args(argv)
    if not os.path.isfile(args.data):
        print(f"SARCOS file not found at {os.path.abspath(args.data)}; pass --data")
        return None
    if args.passes < 1 or args.seeds < 1:
        p.error("--passes and --seeds must be at least 1")
    configure(threads=1)
    import jax
    import numpy as np
    import scipy.io

    data = np.asarray(scipy.io.loadmat(args.data)["sarcos_inv_test"], np.float64)
    runs = []
    for seed in range(args.seeds):
        r = run_seed(data, seed, args.passes)
        runs.append(r)
        later = f"{r['later_passes_per_s']:.0f}" if r["later_passes_per_s"] else "-"
        print(f"seed {seed}: {args.passes} passes x {N_TRAIN} rows in {r['train_s']:.1f} s "
              f"({r['compile_s']:.1f} s tracing+compiling): {r['samples_per_s']:.0f} samples/s "
              f"all passes, {r['first_pass_per_s']:.0f} first pass, {later} later passes, "
              f"{r['steady_per_s']:.0f} without compilation")
    print(f"\n{'joint':>6} " + " ".join(f"{'seed ' + str(r['seed']):>10}" for r in runs)
          + ("  mean ± sd" if len(runs) > 1 else ""))
    nm = np.array([r["test_nmse"] for r in runs])  # (seeds, 7)
    for j in range(7):
        spread = f"  {nm[:, j].mean():.4f} ± {nm[:, j].std(ddof=1):.4f}" if len(runs) > 1 else ""
        print(f"{j + 1:>6} " + " ".join(f"{v:10.4f}" for v in nm[:, j]) + spread)
    means = nm.mean(1)
    spread = f"  {means.mean():.4f} ± {means.std(ddof=1):.4f}" if len(runs) > 1 else ""
    print(f"{'mean':>6} " + " ".join(f"{v:10.4f}" for v in means) + spread)
    for key in ("n_rfs", "n_refused", "n_saturated", "n_capped", "n_rejected"):
        print(f"{key:>11}: " + " | ".join(" ".join(map(str, r[key])) for r in runs))
    print(f"      sizes: {runs[-1]['sizes']}; code {code_version() or '?'}, jax {jax.__version__}")
    out = dict(data=os.path.abspath(args.data), jax=jax.__version__, code=code_version(), runs=runs,
               mean_nmse=means.tolist(),
               mean_nmse_sd=float(means.std(ddof=1)) if len(runs) > 1 else None)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
