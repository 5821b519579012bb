"""The PD gains per friction reading: ``python -m sweeps.calibrate --friction eq9``.

docs/experiment.md §5 [ours]: the gains (K_p = omega^2 diag M(q0), K_d = 2 zeta omega
diag M(q0) of the model, `sweeps.control`), the same for every controller, are chosen so that CT
with the default model (+10 % on inertia, armature and friction) tracks the slow asterisk with an
average joint RMS error near the paper's 0.98 deg. This command repeats that choice for a friction
reading (`sweeps.settings.FRICTION_READINGS`): it runs CT alone (no learning; CT runs at about 90x
real time) for one slow cycle from rest on the reference, once per omega of a list (zeta fixed,
1 by default), on the chosen plant, and picks the omega whose average RMS is closest to the
target. The closed loop is compiled once: the gains are arguments of the jitted loop.

The chosen values are the defaults `sweeps.settings.OMEGA_DEFAULTS`; the search tables are in
``docs/paper_notes.md``. Writes ``--out`` (JSON: the settings, the table, the choice) if given.
"""

from __future__ import annotations

import argparse
import functools
import math
import sys
import time

from sweeps import cli

PAPER_CT_DEG = 0.98  #: the paper's CT average RMS on the slow asterisk (Tables 1 and 2).
DEFAULT_OMEGAS = (3.0, 3.5, 4.0, 4.5, 5.0, 5.5, 6.0, 7.0)


def ct_search(settings, omegas, *, plant: str = "brax") -> list[dict]:
    """CT's RMS joint error (deg) on one slow cycle for each omega, the rest from ``settings``.

    Args:
      settings: a `sweeps.settings.Settings` (friction reading, model_scale, zeta); its omega
        is not used.
      omegas: PD natural frequencies (rad/s), each finite and > 0.
      plant: ``"brax"`` (the experiment's), ``"native"`` or ``"mjx"``.

    Returns:
      One dict per omega, in order: ``omega``, ``rms`` (per joint, deg), ``avg`` (deg),
      ``kp``, ``kd`` (N m/rad, N m s/rad).

    Raises:
      ValueError: on an empty list or an omega that is not a finite positive number.
    """
    from jlwpr._src.checks import is_positive

    omegas = [float(w) for w in omegas]
    if not omegas or not all(is_positive(w) for w in omegas):
        raise ValueError(f"omegas must be a non-empty list of finite numbers > 0, got {omegas}")
    import jax.numpy as jnp
    import numpy as np

    from sweeps.closed_loop import LoopConfig, LoopParams, make_closed_loop
    from sweeps.control import default_gains
    from sweeps.experiment import experiment
    from sweeps.protocol import rms_deg

    exp = experiment(settings)
    ref = exp.refs["slow"]
    loop = make_closed_loop(exp.robot, LoopConfig(controller="ct", plant=plant))
    state0 = loop.init(ref.q[0], jnp.zeros(exp.robot.n))
    rows = []
    for w in omegas:
        gains = default_gains(exp.model, ref.q[0], omega=w, zeta=settings.zeta)
        params = LoopParams(gains=gains)
        _, log = loop.run(exp.model, params, state0, ref)
        rms = rms_deg(log.q, ref.q)
        rows.append(dict(omega=w, rms=rms.tolist(), avg=float(rms.mean()),
                         kp=np.asarray(gains.kp).tolist(), kd=np.asarray(gains.kd).tolist()))
    return rows


def pick(rows: list[dict], target: float = PAPER_CT_DEG) -> dict:
    """The row whose average RMS is closest to ``target`` (non-finite rows never; ties: the
    first, i.e. the lower omega of an ascending list).

    Raises:
      ValueError: if no row has a finite average.
    """
    ok = [r for r in rows if math.isfinite(r["avg"])]
    if not ok:
        raise ValueError("no omega gave a finite CT error")
    return min(ok, key=lambda r: abs(r["avg"] - target))


def markdown(rows: list[dict], best: dict, friction: str, target: float) -> str:
    """The search table (Markdown), the chosen row marked."""
    n = len(rows[0]["rms"])
    out = [f"CT, one slow cycle, friction `{friction}` (RMS joint error, deg; target "
           f"{target:g} deg)", "",
           "| omega (rad/s) | " + " | ".join(str(j + 1) for j in range(n)) + " | Avg |",
           "|" + "---|" * (n + 2)]
    for r in rows:
        mark = " **<-**" if r is best else ""
        out.append(f"| {r['omega']:g} | " + " | ".join(f"{v:.2f}" for v in r["rms"])
                   + f" | {r['avg']:.3f}{mark} |")
    return "\n".join(out) + "\n"


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m sweeps.calibrate",
                                description=__doc__.split("\n")[0])
    cli.add_plant_and_friction(p)
    p.add_argument("--omega", type=functools.partial(cli.floats, positive=True),
                   default=list(DEFAULT_OMEGAS),
                   help="comma-separated natural frequencies (rad/s) to try, default "
                        + ",".join(f"{w:g}" for w in DEFAULT_OMEGAS))
    p.add_argument("--target", type=float, default=PAPER_CT_DEG,
                   help=f"average RMS to aim at (deg, default {PAPER_CT_DEG})")
    p.add_argument("--config", default=None, help="JSON file of settings (sweeps.settings)")
    p.add_argument("--out", default=None, help="write the search as JSON to this file")
    return p.parse_args(argv)


def main(argv=None) -> int:
    """0 on success, 2 on bad input."""
    args = parse_args(argv)
    from dynamics.runtime import compilation_cache_dir, configure
    from sweeps.settings import InputError

    configure(threads=1, compilation_cache=compilation_cache_dir())
    t0 = time.time()
    try:
        settings = cli.settings(args)
    except InputError as err:
        print(f"python -m sweeps.calibrate: error: {err}", file=sys.stderr)
        return 2
    rows = ct_search(settings, args.omega, plant=args.plant)
    best = pick(rows, args.target)
    print(markdown(rows, best, settings.friction, args.target))
    print(f"friction {settings.friction}: omega = {best['omega']:g} rad/s (zeta "
          f"{settings.zeta:g}) gives {best['avg']:.3f} deg; {time.time() - t0:.0f} s")
    if args.out:
        from sweeps.report import write_json

        write_json(args.out, dict(settings=settings.to_dict(), plant=args.plant,
                                  target=args.target, rows=rows, best=best))
    return 0


if __name__ == "__main__":
    sys.exit(main())
