"""The vocabulary the command lines share (`sweeps.paper`, `sweeps.grid`, `sweeps.calibrate`).

- ``--protocol smoke|quick|full``: the training times of docs/experiment.md §6
  (`sweeps.protocol.PROTOCOLS`; quick by default);
- ``--controllers full,gravity-residual``: LWPR controllers, each a prior kind of
  `dynamics.make_prior` with the suffix ``-residual`` for the residual mode (the paper's mode,
  eq. 8's Taylor RFs, is the default);
- ``--plant``, ``--friction`` (eq. 9's reading, `sweeps.settings`), ``--sample`` (the learning
  sample's acceleration, docs/experiment.md §5), ``--config``, ``--out`` (`check_out`).

Nothing here imports JAX at module level: the commands configure it before it starts.
"""

from __future__ import annotations

import argparse

MODES = ("taylor", "residual")  #: the learner's modes (those of `jlwpr`'s prior learner).


def add_protocol(p: argparse.ArgumentParser, help_: str) -> None:
    from sweeps.protocol import PROTOCOLS

    p.add_argument("--protocol", choices=tuple(PROTOCOLS), default="quick", help=help_)


def add_controllers(p: argparse.ArgumentParser, default: str, help_: str) -> None:
    p.add_argument("--controllers", default=default, help=help_)


def add_plant_and_friction(p: argparse.ArgumentParser) -> None:
    from sweeps.closed_loop import PLANTS
    from sweeps.settings import FRICTION_READINGS

    p.add_argument("--plant", choices=PLANTS, default="brax")
    p.add_argument("--friction", choices=FRICTION_READINGS, default=None,
                   help="reading of the paper's friction (eq. 9) for the robot, the priors and "
                        "CT: rtb (RTB's rne, |G| Tc and G^2 B at the joint), eq9 (RTB's Tc and B "
                        "as they stand), none; overrides the --config file's (default there: rtb)")


def add_sample(p: argparse.ArgumentParser) -> None:
    from sweeps.settings import SAMPLES

    p.add_argument("--sample", choices=SAMPLES, default=None,
                   help="the learning sample's acceleration (docs/experiment.md §5): observed "
                        "trains at (q, qd, qdd_obs) -> u, desired at the prediction's query "
                        "(q, qd, qdd_d) -> u (eq. 2 read literally); overrides the --config "
                        "file's (default there: observed)")


def split_controller(name: str) -> tuple[str, str]:
    """(prior kind, mode) of a controller name: ``full`` -> (full, taylor), ``full-residual``."""
    prior, _, mode = name.partition("-")
    return prior, mode or "taylor"


def controller_name(prior: str, mode: str) -> str:
    """The inverse of `split_controller`."""
    return prior + ("-residual" if mode == "residual" else "")


CONTROLLERS_EXPECTED = ("expected comma-separated prior kinds of {kinds}, each optionally with "
                        "the suffix -residual")


def controller_names(text: str) -> list[str]:
    """The controllers of ``--controllers`` (``prior`` or ``prior-residual``), validated, at
    least one.

    Raises:
      InputError: on an empty list (``,``), an unknown prior kind or mode.
    """
    from dynamics.priors import PRIOR_KINDS
    from sweeps.settings import InputError

    names = list(dict.fromkeys(n.strip() for n in text.split(",") if n.strip()))
    if not names:
        raise InputError("no controller in --controllers: "
                         + CONTROLLERS_EXPECTED.format(kinds=PRIOR_KINDS) + f", got {text!r}")
    for n in names:
        prior, mode = split_controller(n)
        if prior not in PRIOR_KINDS or mode not in MODES:
            raise InputError(f"unknown controller {n!r} in --controllers: "
                             + CONTROLLERS_EXPECTED.format(kinds=PRIOR_KINDS))
    return names


def check_out(path: str) -> None:
    """``--out``: create the results folder and check that files can be written there, before
    any work.

    Raises:
      InputError: naming the folder, if it cannot be created or written (a file, a folder
        under a file, a read-only folder).
    """
    import os
    import tempfile

    from sweeps.settings import InputError

    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write_check_"):
            pass
    except OSError as err:
        raise InputError(f"cannot write the results folder {path}: "
                         f"{err.strerror or err}") from None


def settings(args):
    """The `Settings` of ``--config`` with ``--friction`` and ``--sample`` over the file's,
    checked.

    Raises:
      InputError: naming the file, on a bad setting.
    """
    from sweeps.settings import Settings

    overrides = {k: getattr(args, k) for k in ("friction", "sample")
                 if getattr(args, k, None) is not None} or None
    return Settings.from_json(args.config, overrides).check(args.config)


def floats(text: str, *, positive: bool = False) -> list[float]:
    """Comma-separated numbers (an argparse type); ``positive``: each finite and > 0."""
    from jlwpr._src.checks import is_positive

    try:
        out = [float(v) for v in text.split(",") if v.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from err
    if not out:
        raise argparse.ArgumentTypeError(f"expected at least one number, got {text!r}")
    if positive and not all(is_positive(v) for v in out):
        raise argparse.ArgumentTypeError(f"expected finite numbers > 0, got {text!r}")
    return out
