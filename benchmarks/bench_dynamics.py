"""Speed of the Puma 560 model: inverse and forward dynamics, the 6x18 Jacobian, the plants, oracles.

Prints a table and writes JSON (default ``benchmarks/results_dynamics.json``). Compile time is
reported separately from steady-state time (the median of calls over at least 0.5 s). Usage::

    python -m benchmarks.bench_dynamics [--quick] [--out PATH]
"""

from __future__ import annotations

import argparse
import json

from dynamics.runtime import configure

configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import dynamics  # noqa: E402
from benchmarks.timing import compiled, machine, timed  # noqa: E402
from dynamics.plant import brax_plant, native_plant  # noqa: E402


def states(n, seed=0):
    rng = np.random.default_rng(seed)
    robot = dynamics.puma560()
    qlim = np.asarray(robot.qlim)
    q = rng.uniform(qlim[:, 0], qlim[:, 1], (n, 6))
    return np.concatenate([q, rng.uniform(-3, 3, (n, 6)), rng.uniform(-10, 10, (n, 6))], 1)


def bench_model(batches, results):
    robot = dynamics.puma560()

    def tau(x):
        return dynamics.inverse_dynamics(robot, x[:6], x[6:12], x[12:])

    def qdd(x):  # the third block of a state taken as torques (|tau| <= 10 N m)
        return dynamics.forward_dynamics(robot, x[:6], x[6:12], x[12:])

    fns = {
        "inverse_dynamics": tau,
        "jacfwd": jax.jacfwd(tau),
        "jacrev": jax.jacrev(tau),
        "forward_dynamics": qdd,
    }
    for name, fn in fns.items():
        for b in batches:
            x = jnp.asarray(states(b))
            c, tc = compiled(jax.vmap(fn), x)
            t = timed(c, x, repeat=1, min_time=0.5, stat="median").steady_s
            results.append(dict(what=name, batch=b, us_per_state=1e6 * t / b, compile_s=tc))
            print(f"{name:18s} batch {b:6d}: {1e6 * t / b:9.3f} us/state   (compile {tc:.2f} s)")
    # Per call from Python with one state (dispatch included).
    x1 = jnp.asarray(states(1)[0])
    for name, fn in fns.items():
        c, tc = compiled(fn, x1)
        t = timed(c, x1, repeat=1, min_time=0.5, stat="median").steady_s
        results.append(
            dict(what=f"{name} single call", batch=1, us_per_state=1e6 * t, compile_s=tc)
        )
        print(f"{name:18s} single call : {1e6 * t:9.3f} us       (compile {tc:.2f} s)")
    # Inside a jitted lax.scan, one state per step (the closed loop's situation).
    steps = 2000
    xs = jnp.asarray(states(steps))
    for name, fn in fns.items():

        def scan(xs, fn=fn):
            return jax.lax.scan(lambda acc, x: (acc + jnp.sum(fn(x)), None), 0.0, xs)[0]

        c, tc = compiled(scan, xs)
        t = timed(c, xs, repeat=1, min_time=1.0, stat="median").steady_s
        results.append(
            dict(what=f"{name} in scan", batch=1, us_per_state=1e6 * t / steps, compile_s=tc)
        )
        print(f"{name:18s} in lax.scan : {1e6 * t / steps:9.3f} us/step  (compile {tc:.2f} s)")


def bench_plants(results, steps):
    robot = dynamics.puma560()
    q0 = jnp.asarray(np.deg2rad([0, 33.4, -192.0, 0, 68.6, 0]))
    for name, make in (("native", native_plant), ("brax", brax_plant)):
        plant = make(robot)
        taus = jnp.asarray(np.random.default_rng(0).normal(0, 5, (steps, 6)))
        s0 = plant.init(q0, jnp.zeros(6))

        def roll(s, taus, plant=plant):
            return jax.lax.scan(lambda s, u: (plant.step(s, u), None), s, taus)[0]

        c, tc = compiled(roll, s0, taus)
        t = timed(c, s0, taus, repeat=1, min_time=1.0, stat="median").steady_s
        results.append(
            dict(
                what=f"{name} plant step in scan",
                batch=1,
                us_per_state=1e6 * t / steps,
                compile_s=tc,
            )
        )
        print(
            f"{name:6s} plant step in lax.scan: {1e6 * t / steps:8.3f} us/step (compile {tc:.2f} s)"
        )
        for b in (32,):
            s0b = jax.vmap(plant.init)(jnp.tile(q0, (b, 1)), jnp.zeros((b, 6)))
            c, tc = compiled(jax.vmap(roll, in_axes=(0, None)), s0b, taus)
            t = timed(c, s0b, taus, repeat=1, min_time=1.0, stat="median").steady_s
            per = 1e6 * t / steps / b
            results.append(
                dict(
                    what=f"{name} plant step in scan, vmap {b}",
                    batch=b,
                    us_per_state=per,
                    compile_s=tc,
                )
            )
            print(
                f"{name:6s} plant step, vmap {b}:     {per:8.3f} us/step/sim (compile {tc:.2f} s)"
            )


def bench_oracles(results, n):
    import pinocchio as pin
    import roboticstoolbox as rtb

    from tests.dynamics.oracles import pinocchio_model

    robot = dynamics.puma560()
    model = pinocchio_model(robot)
    data = model.createData()
    x = states(n)
    q, qd, qdd = x[:, :6], x[:, 6:12], x[:, 12:]
    for name, fn in (
        ("pinocchio rnea", lambda i: pin.rnea(model, data, q[i], qd[i], qdd[i])),
        (
            "pinocchio computeRNEADerivatives",
            lambda i: pin.computeRNEADerivatives(model, data, q[i], qd[i], qdd[i]),
        ),
    ):
        per = 1e6 * timed(lambda fn=fn: [fn(i) for i in range(n)], repeat=0).first_s / n
        results.append(dict(what=name, batch=1, us_per_state=per, compile_s=0.0))
        print(f"{name:34s}: {per:8.3f} us/state (Python loop)")
    p = rtb.models.DH.Puma560()
    m = min(n, 2000)
    per = 1e6 * timed(lambda: [p.rne(q[i], qd[i], qdd[i]) for i in range(m)], repeat=0).first_s / m
    results.append(dict(what="rtb rne single", batch=1, us_per_state=per, compile_s=0.0))
    print(f"{'rtb rne (single state)':34s}: {per:8.3f} us/state")
    per = 1e6 * timed(p.rne, q, qd, qdd, repeat=0).first_s / n
    results.append(dict(what="rtb rne trajectory", batch=n, us_per_state=per, compile_s=0.0))
    print(f"{'rtb rne (trajectory)':34s}: {per:8.3f} us/state")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller batches and fewer steps")
    ap.add_argument("--out", default="benchmarks/results_dynamics.json")
    args = ap.parse_args(argv)
    batches = (1, 100, 1000) if args.quick else (1, 100, 10_000)
    results = []
    bench_model(batches, results)
    bench_plants(results, 1000 if args.quick else 5000)
    bench_oracles(results, 1000 if args.quick else 10_000)
    meta = machine()
    with open(args.out, "w") as f:
        json.dump(dict(meta=meta, results=results), f, indent=1)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
