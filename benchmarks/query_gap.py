"""Where the learner is queried and where it learns, cycle by cycle (docs/paper_notes.md).

Usage::

    python -m benchmarks.query_gap [--prior gravity|full] [--slow 3] [--stage fast]
                                   [--cycles 4] [--friction rtb|eq9] [--kappa 1]
                                   [--init-D 8:200:2] [--sample observed|desired] [--ct]
                                   [--out FILE.json]

The controller queries LWPR at x* = (q, q̇, q̈_d) and trains it on (q, q̇, q̈_obs) -> u, or with
``--sample desired`` on (q, q̇, q̈_d) -> u, at the query itself (docs/experiment.md §5).
Where tracking lags, q̈_obs is far from q̈_d, and what is learned at observed samples need not
reach the queries. After ``--slow`` slow cycles of training (the quick
protocol's Table 2: 3), ``--cycles`` cycles of ``--stage`` are run and logged, and per cycle
this prints, averaged over joints (RMS / median of |.|, N m, against the true inverse dynamics
τ(x*) of the plant at the query):

- ``ff``: the feed-forward the loop applied, û(x*) at prediction time;
- ``gravity``: G(q) alone, what a learner adds nothing to;
- ``learned_at_query``: the learner at the cycle's end, at the cycle's queries x*;
- ``learned_at_sample``: the learner at the cycle's end, at its samples x_s, against the
  applied u; ``truth_at_sample``, τ(x_s) - u, is 0 for observed samples (x_s = x_obs: the
  applied torque is the plant's inverse dynamics there) and the feedback torque's share for
  desired ones (x_s = x*);
- ``new_at_query``: the share of queries with no RF above w_gen at the cycle's start (each
  creates a prior RF, paper Fig. 1);
- ``|q̈_d - q̈_obs|``: the median gap, in units of the RFs' initial half-width in q̈ (where
  the activation falls to w_gen).

``--ct`` also prints the tracking of CT over as many cycles of ``--stage`` in a row from rest:
the baseline for cycles that follow cycles (the tables' CT row is one cycle from rest).
"""

from __future__ import annotations

import argparse
import functools
import json
import sys

from dynamics.runtime import compilation_cache_dir, configure

configure(threads=1, compilation_cache=compilation_cache_dir())

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import dynamics  # noqa: E402
import jlwpr  # noqa: E402
from sweeps import protocol as proto  # noqa: E402
from sweeps.closed_loop import LoopConfig, Reference, make_closed_loop, sample_input  # noqa: E402
from sweeps.experiment import experiment  # noqa: E402
from sweeps.settings import LWPR_DEFAULTS, SAMPLES, Settings, init_lwpr  # noqa: E402


def rms(a) -> float:
    """Per-joint RMS over the cycle, averaged over joints."""
    return float(np.mean(np.sqrt(np.mean(np.square(np.asarray(a)), axis=0))))


def median(a) -> float:
    """Per-joint median of |a| over the cycle, averaged over joints (blind to the few steps
    where q̇ chatters about a reversal and the Coulomb torque flips)."""
    return float(np.mean(np.median(np.abs(np.asarray(a)), axis=0)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prior", default="gravity", choices=("gravity", "full"))
    ap.add_argument("--friction", default="rtb", choices=("rtb", "eq9"))
    ap.add_argument("--slow", type=int, default=3, help="slow training cycles first")
    ap.add_argument("--stage", default="fast", choices=("slow", "fast"), help="the measured one")
    ap.add_argument("--cycles", type=int, default=4, help="cycles measured")
    ap.add_argument("--kappa", type=float, default=Settings.kappa,
                    help="pseudo-count of the prior's Taylor model in a new RF")
    ap.add_argument("--init-D", default=None, help="q:qd:qdd blocks of init_D (default: "
                    "the experiment's)")
    ap.add_argument("--sample", default="observed", choices=SAMPLES,
                    help="the learning sample's reading (docs/experiment.md §5)")
    ap.add_argument("--ct", action="store_true", help="also CT's tracking over the cycles")
    ap.add_argument("--out", default="query_gap.json")
    args = ap.parse_args(argv)

    lwpr = dict(LWPR_DEFAULTS)
    if args.init_D:
        lwpr["init_D"] = tuple(float(v) for v in args.init_D.split(":"))
    exp = experiment(Settings(friction=args.friction, kappa=args.kappa, lwpr=lwpr,
                              sample=args.sample))
    loop = make_closed_loop(exp.robot, LoopConfig(controller="lwpr", prior=args.prior,
                                                  sample=args.sample))
    lw = init_lwpr(exp.settings, exp.norm_in, exp.norm_out)
    state = loop.init(exp.traj["slow"].q[0], jnp.zeros(exp.robot.n), lw)
    params, ref = exp.loop_params(), exp.refs[args.stage]
    chunk = exp.refs["fast"].q.shape[0]  # one fast cycle, a fifth of a slow one
    if args.slow:
        state, slow = proto.run_stage(loop, exp.model, params, state, exp.refs["slow"],
                                      args.slow, chunk=chunk)
        print(f"{args.prior} prior, {args.friction}: {args.slow} slow cycles, the last "
              f"{slow.rms[-1].mean():.2f} deg")
    pieces = [Reference(*(a[i : i + chunk] for a in ref)) for i in range(0, ref.q.shape[0], chunk)]

    tau = jax.jit(jax.vmap(lambda q, qd, qdd: dynamics.inverse_dynamics(exp.robot, q, qd, qdd)))
    grav = jax.jit(jax.vmap(lambda q: dynamics.gravity(exp.model, q)))
    p = state.lwpr.params
    d_qdd = np.asarray(exp.settings.lwpr["init_D"])[2]  # the q̈ block, normalised units
    half_width = np.sqrt(2.0 * np.log(1.0 / float(p.w_gen)) / d_qdd)
    rows = []
    for c in range(args.cycles):
        start, logs = state.lwpr, []
        for piece in pieces:
            state, log = proto._run_chunk(loop, exp.model, params, state, piece)
            logs.append(log)
        log = jax.tree.map(lambda *a: jnp.concatenate(a), *logs)
        q, qd, qdd_d = log.q, log.qd, ref.qdd
        x_q = jnp.concatenate([q, qd, qdd_d], axis=1)
        x_s = jax.vmap(functools.partial(sample_input, args.sample))(q, qd, log.qdd, qdd_d)
        t_q = tau(q, qd, qdd_d)
        w0 = np.asarray(jlwpr.predict(start, x_q).w_max)
        gap = np.abs(np.asarray(qdd_d - log.qdd)) / np.asarray(p.norm_in)[None, 2 * q.shape[1]:]
        errors = dict(ff=log.u_ff - t_q, gravity=grav(q) - t_q,
                      learned_at_query=jlwpr.predict(state.lwpr, x_q).mean - t_q,
                      learned_at_sample=jlwpr.predict(state.lwpr, x_s).mean - log.u,
                      truth_at_sample=tau(*jnp.split(x_s, 3, axis=1)) - log.u)
        row = dict(
            cycle=c + 1,
            rms_deg=float(np.mean(proto.rms_deg(np.asarray(q), np.asarray(ref.q)))),
            rms={k: rms(e) for k, e in errors.items()},
            median={k: median(e) for k, e in errors.items()},
            new_at_query=float(np.mean(w0 <= float(p.w_gen))),
            qdd_gap=float(np.median(gap) / half_width),
            rfs=int(np.asarray(jlwpr.num_rfs(state.lwpr)).mean()),
        )
        rows.append(row)
        both = ", ".join(f"{k} {row['rms'][k]:.1f}/{row['median'][k]:.1f}" for k in errors)
        print(f"{args.stage} {row['cycle']}: {row['rms_deg']:.2f} deg | {both} N m | new_at_query "
              f"{row['new_at_query']:.2f} | |qdd_d - qdd_obs| {row['qdd_gap']:.2f} half-widths"
              f" | {row['rfs']} RFs per output")
    ct = None
    if args.ct:
        ct_loop = make_closed_loop(exp.robot, LoopConfig(controller="ct"))
        ct_state = ct_loop.init(ref.q[0], jnp.zeros(exp.robot.n), None)
        _, r = proto.run_stage(ct_loop, exp.model, params, ct_state, ref, args.cycles,
                               chunk=chunk)
        ct = r.rms.mean(axis=1).tolist()
        print(f"CT, {args.cycles} {args.stage} cycles in a row from rest: "
              + ", ".join(f"{v:.3f}" for v in ct) + " deg")
    with open(args.out, "w") as f:
        json.dump(dict(prior=args.prior, friction=args.friction, sample=args.sample,
                       kappa=args.kappa, slow=args.slow,
                       stage=args.stage, settings=exp.settings.to_dict(), rows=rows,
                       ct_rms_deg=ct), f, indent=1)
    print(f"written {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
