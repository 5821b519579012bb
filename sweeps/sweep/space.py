"""The search space of a sweep: its axes, configurations and their traced values.

A configuration is a dict over `AXES`: the traced hyperparameters `TRACED` (vmapped, one
compilation for all their values; ``init_D`` an `sweeps.settings.InitD`) and the static
`STATIC` (one compilation per value): its controller, ``prior`` (a kind of `dynamics.make_prior`)
and ``mode`` (``taylor``, the paper's, or ``residual``; `sweeps.cli.split_controller`). Axes a configuration
does not set come from the base `Settings` (`default_config`, `complete`); `pack` validates the
values by `jlwpr.make_params` and stacks their `jlwpr.LWPRParams` before anything is traced.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

import jlwpr
from dynamics.priors import PRIOR_KINDS
from sweeps.cli import MODES
from sweeps.experiment import Experiment
from sweeps.settings import Settings, init_D_value, lwpr_params

TRACED = ("w_gen", "init_D", "init_alpha", "penalty", "kappa")
STATIC = ("prior", "mode")
AXES = TRACED + STATIC

#: Log-uniform ranges of `random_search` [ours]; init_D is drawn per block.
RANDOM_RANGES = dict(w_gen=(0.02, 0.5), init_D=(0.05, 200.0), init_alpha=(0.3, 300.0),
                     penalty=(1e-8, 1e-3), kappa=(0.1, 100.0))


def normalise_config(cfg: dict[str, Any]) -> dict[str, Any]:
    """Canonical form: floats, ``init_D`` an `InitD`, known keys only, in the order of `AXES`.

    Raises:
      ValueError: on an unknown axis, an init_D of another shape, an unknown prior kind or
        mode.
    """
    unknown = set(cfg) - set(AXES)
    if unknown:
        raise ValueError(f"unknown sweep axes {sorted(unknown)}; known: {AXES}")
    out = {k: float(np.asarray(cfg[k])) for k in TRACED if k != "init_D" and k in cfg}
    if "init_D" in cfg:
        out["init_D"] = init_D_value(cfg["init_D"])
    for k, values in (("prior", PRIOR_KINDS), ("mode", MODES)):
        if k in cfg:
            if cfg[k] not in values:
                raise ValueError(f"{k} must be one of {values}, got {cfg[k]!r}")
            out[k] = str(cfg[k])
    return {k: out[k] for k in AXES if k in out}


def default_config(settings: Settings, prior: str = "full", mode: str = "taylor"
                   ) -> dict[str, Any]:
    """The configuration of the base settings with a controller (the row the best one of that
    controller is compared with)."""
    lw, ref = settings.lwpr, jlwpr.make_params(1)  # ref: the reference's defaults
    return normalise_config(
        dict(
            w_gen=lw.get("w_gen", ref.w_gen),
            init_D=lw.get("init_D", ref.init_D[0]),
            init_alpha=lw.get("init_alpha", ref.init_alpha[0]),
            penalty=lw.get("penalty", ref.penalty),
            kappa=settings.kappa,
            prior=prior,
            mode=mode,
        )
    )


def complete(cfg: dict[str, Any], base: dict[str, Any]) -> dict[str, Any]:
    """``cfg`` with the axes it does not set taken from ``base``."""
    return normalise_config({**base, **cfg})


def config_key(cfg: dict[str, Any]) -> str:
    """A stable text key of a (complete) configuration, for resuming."""
    return json.dumps(normalise_config(cfg), sort_keys=True)


def row_config(row: dict[str, Any]) -> dict[str, Any]:
    """The configuration of a results row."""
    return normalise_config({k: row[k] for k in AXES if k in row})


def grid(**axes: Sequence[Any]) -> list[dict[str, Any]]:
    """The Cartesian product of the given axes (names of `AXES`), in order."""
    names = [k for k in AXES if k in axes]
    if set(axes) - set(names):
        raise ValueError(f"unknown sweep axes {sorted(set(axes) - set(names))}; known: {AXES}")
    values = [list(axes[k]) for k in names]
    if any(len(v) == 0 for v in values):
        raise ValueError("every sweep axis needs at least one value")
    return [normalise_config(dict(zip(names, combo, strict=True)))
            for combo in itertools.product(*values)]


def random_search(n: int, seed: int = 0, axes: Sequence[str] = ("w_gen", "init_D", "init_alpha"),
                  ranges: dict | None = None,
                  controllers: Sequence[tuple[str, str]] = (("full", "taylor"),)
                  ) -> list[dict[str, Any]]:
    """``n`` configurations drawn log-uniformly from ``ranges`` (default `RANDOM_RANGES`), each
    with a controller (prior, mode) drawn from ``controllers``."""
    ranges = {**RANDOM_RANGES, **(ranges or {})}
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        c: dict[str, Any] = {}
        for k in axes:
            lo, hi = ranges[k]
            size = 3 if k == "init_D" else None
            c[k] = np.exp(rng.uniform(np.log(lo), np.log(hi), size=size))
        c["prior"], c["mode"] = controllers[rng.integers(len(controllers))]
        out.append(normalise_config(c))
    return out


def settings_for(base: Settings, cfg: dict[str, Any]) -> Settings:
    """The `Settings` of one configuration (the file ``sweeps.paper --config`` reads)."""
    lw = dict(base.lwpr)
    for k in ("w_gen", "init_D", "init_alpha", "penalty"):
        if k in cfg:
            lw[k] = cfg[k]
    kappa = cfg.get("kappa", base.kappa)
    return dataclasses.replace(base, lwpr=lw, kappa=float(kappa))


def pack(exp: Experiment, cfgs: Sequence[dict[str, Any]]) -> jlwpr.LWPRParams:
    """Validate the configurations' traced hyperparameters and stack them on axis 0 (numpy
    leaves): the learner's `jlwpr.LWPRParams` of each, ``kappa`` among them.

    Raises:
      ValueError: on an invalid value (by `Settings` and `jlwpr.make_params`).
    """
    ps = [lwpr_params(settings_for(exp.settings, c), exp.norm_in, exp.norm_out) for c in cfgs]
    return jax.tree_util.tree_map(lambda *a: np.stack([np.asarray(x) for x in a]), *ps)
