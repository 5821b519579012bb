"""The experiment's numeric settings [ours]: gains, LWPR hyperparameters, prior strength.

One `Settings` value holds every overridable number; ``Settings.from_json`` reads the JSON file of
``python -m sweeps.paper --config FILE`` (a later sweep writes it), e.g.::

    {"omega": 5.0, "zeta": 1.0, "kappa": 1.0,
     "lwpr": {"init_D": 0.5, "w_gen": 0.1, "init_alpha": 10.0}, "capacity": 256}

LWPR inputs are normalised by the typical range of (q, qd, qdd) on the slow task (``norm_in``:
the peak-to-peak range of q, the peak |qd| and the peak |qdd| of the slow asterisk, floored at
0.05 rad, 0.1 rad/s and 1 rad/s^2) and outputs by the slow task's peak |tau| of the model
(``norm_out``), so init_D is in units of those ranges (the reference default 25 I in raw units is
far too narrow for 18-D). Diagonal metric (``diag_only``), the reference's metric learning rule.

init_D = (8, 200, 2) per block (q, qd, qdd) and w_gen = 0.05: the best of a search over the
quick protocol with room (docs/paper_notes.md, "Results with room"; score 0.82 deg against 1.03
for the former (2, 50, 0.5) and w_gen 0.1). Narrow RFs, narrowest in qd: the RTB Puma's Coulomb
friction is a step of up to 2 x 25 N m (joint 1) at qd = 0 that a local linear model cannot
follow, and an RF that straddles a velocity reversal predicts the wrong friction sign; with
them the paper's learner beats CT on the slow asterisk (0.74 against 1.05 deg after 21.6 s).
They make many RFs (about 2,300 per output on the quick protocol), so the capacity is a
ceiling (16,384 per output; the no-prior learner held 9,730 on the full protocol) that a closed
loop, alone or in a sweep's batch, grows to as it needs (from `LOOP_CAPACITY`, a batch from
`BATCH_CAPACITY`).
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import numpy as np

import jlwpr
from jlwpr._src import checks


class InputError(ValueError):
    """Bad user input (a setting, a command-line value, an output folder), reported in plain
    words before any work; the command lines print it and exit with status 2."""


FRICTION_READINGS = ("rtb", "eq9", "none")
"""Readings of the paper's friction, `Settings.friction` (= `dynamics.FRICTION_READINGS`)."""

OMEGA_DEFAULTS: dict[str, float] = {"rtb": 5.0, "eq9": 3.5, "none": 3.5}
"""The PD natural frequency (rad/s, zeta = 1) per friction reading when the settings do not set
omega: the value of `sweeps.calibrate`'s search at which CT with the +10 % model gives about the
paper's 0.98 deg average RMS on one slow cycle (brax plant; table in docs/paper_notes.md)."""

SAMPLES = ("observed", "desired")
"""Readings of the learning sample's acceleration, `Settings.sample` (docs/experiment.md §5):
``observed`` trains at (q, qd, qdd_obs) -> u, the plant's inverse dynamics; ``desired`` at
(q, qd, qdd_d) -> u, the prediction's own query (the paper's eq. 2 read literally,
feedback-error learning)."""

SAMPLE_CAPTIONS = {"observed": "learning sample (q, qd, qdd_obs) -> u (observed)",
                   "desired": "learning sample (q, qd, qdd_d) -> u (desired)"}
"""How a table's caption names the reading of `SAMPLES` (`sweeps.paper`)."""

LEARNER_DTYPES = ("float64", "float32")
"""Float dtypes of the learner (`Settings.dtype`); the dynamics, plant and controller stay float64."""

LWPR_DEFAULTS: dict[str, Any] = dict(
    # normalised units, per block (q, qd, qdd): an RF spans about 2 / sqrt(D) task ranges; narrow
    # in qd so that an RF rarely straddles a velocity reversal (the Coulomb step)
    init_D=(8.0, 200.0, 2.0),
    init_alpha=10.0,
    w_gen=0.05,
    w_prune=0.95,
)  # every other hyperparameter keeps the reference's default (jlwpr.make_params)


@dataclasses.dataclass(frozen=True)
class Settings:
    """Overridable numbers of the experiment (defaults are ours; module docstring).

    Attributes:
      omega, zeta: PD natural frequency (rad/s) and damping ratio (`sweeps.control`); omega
        None (the default) is the friction reading's calibrated value, `OMEGA_DEFAULTS`
        (resolved at construction: ``dataclasses.replace(s, friction=...)`` keeps the old
        omega, ``Settings.from_dict({**d, "friction": ...})`` takes the new default).
      kappa: pseudo-count of the prior's Taylor model in a new RF, the learner's hyperparameter
        (`jlwpr.LWPRParams`, `lwpr_params`).
      capacity: RF slots per output at most (a ceiling, `jlwpr.init`'s ``capacity_limit``: a
        closed loop grows to it as its learner needs, a vmapped sweep allocates it).
      active_size: RFs visited per update/prediction at most (top-k of the activations; the
        ceiling ``active_limit``).
      max_reg: PLS directions per RF at most (the ceiling ``reg_limit``).
      lwpr: LWPR hyperparameters by the reference's names (`jlwpr.init`), without norm_in/out.
      model_scale: the controller's model is `dynamics.perturb(robot, scale=model_scale)`.
      friction: the reading of the paper's friction (eq. 9) for the true robot, and so for the
        model, the priors and CT (`FRICTION_READINGS`, `dynamics.with_friction`): ``rtb``
        (RTB's ``rne``, joint side |G| Tc and G^2 B; the default), ``eq9`` (RTB's Tc and B as
        they stand) or ``none``.
      dtype: float dtype of the learner's state and hyperparameters (`LEARNER_DTYPES`). Its
        inputs and outputs are cast at the learner's boundary; the prior's Taylor models come
        from the float64 model and are stored in this dtype.
      sample: the acceleration of the learning sample (`SAMPLES`, docs/experiment.md §5):
        ``observed`` (the default) trains at (q, qd, qdd_obs) -> u, ``desired`` at the
        prediction's query (q, qd, qdd_d) -> u; the closed loop's `LoopConfig.sample`.
    """

    omega: float | None = None
    zeta: float = 1.0
    kappa: float = 1.0
    capacity: int = 16384
    active_size: int = 8
    max_reg: int = 2
    lwpr: dict = dataclasses.field(default_factory=lambda: dict(LWPR_DEFAULTS))
    model_scale: float = 1.1
    dtype: str = "float64"
    friction: str = "rtb"
    sample: str = "observed"

    def __post_init__(self):
        """Types and ranges of every field, without JAX (`check` adds the LWPR ranges); an
        omega of None becomes the friction reading's calibrated default (`OMEGA_DEFAULTS`),
        ``lwpr["init_D"]`` an `InitD`.

        Raises:
          InputError: naming the field, what it must be and what it got.
        """
        if not isinstance(self.friction, str) or self.friction not in FRICTION_READINGS:
            raise InputError(f"friction must be one of {FRICTION_READINGS}, got "
                             f"{checks.shown(self.friction)}")
        if not isinstance(self.sample, str) or self.sample not in SAMPLES:
            raise InputError(f"sample must be one of {SAMPLES}, got {checks.shown(self.sample)}")
        if self.omega is None:
            object.__setattr__(self, "omega", OMEGA_DEFAULTS[self.friction])
        for name in ("omega", "zeta", "kappa", "model_scale"):
            _positive(name, getattr(self, name))
        for name, lo in (("capacity", 2), ("active_size", 2), ("max_reg", 1)):
            _integer(name, getattr(self, name), lo)
        if self.active_size > self.capacity:
            raise InputError(f"active_size ({self.active_size}) must be <= capacity "
                             f"({self.capacity})")
        if self.max_reg > 18:
            raise InputError(f"max_reg must be <= 18 (the input dimension), got {self.max_reg}")
        if self.dtype not in LEARNER_DTYPES:
            raise InputError(f"dtype must be one of {LEARNER_DTYPES}, got {self.dtype!r}")
        if not isinstance(self.lwpr, dict):
            raise InputError(f"lwpr must be an object of LWPR hyperparameters, got "
                             f"{checks.shown(self.lwpr)}")
        unknown = sorted(set(self.lwpr) - set(LWPR_NAMES))
        if unknown:
            raise InputError(f"unknown LWPR hyperparameter(s) {unknown} in lwpr; known: "
                             f"{sorted(LWPR_NAMES)}")
        for k, v in self.lwpr.items():
            if not _numeric(v):
                raise InputError(f"lwpr.{k} must be a number (or a list of numbers), got "
                                 f"{checks.shown(v)}")
        if "init_D" in self.lwpr:
            try:
                init_D = init_D_value(self.lwpr["init_D"])
            except ValueError as err:
                raise InputError(str(err)) from None
            object.__setattr__(self, "lwpr", {**self.lwpr, "init_D": init_D})

    def check(self, source: str | None = None) -> Settings:
        """Also the LWPR hyperparameters' ranges (`jlwpr.make_params`); returns ``self``.
        ``source`` (the settings file) is named in the error.

        Creates JAX arrays: call it after `dynamics.runtime.configure` (and
        ``jax.distributed.initialize``), before anything compiles.

        Raises:
          InputError: on an invalid hyperparameter.
        """
        try:
            lwpr_params(self, np.ones(18), np.ones(6))
        except ValueError as err:
            raise InputError(f"{source + ': ' if source else ''}lwpr: {err}") from None
        return self

    @classmethod
    def from_dict(cls, d: dict) -> Settings:
        """Defaults updated by ``d`` (``lwpr`` is merged key by key).

        Raises:
          InputError: on an unknown key or a wrong type or value (`__post_init__`).
        """
        if not isinstance(d, dict):
            raise InputError(f"settings must be a JSON object, got {checks.shown(d)}")
        d = dict(d)
        known = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(d) - set(known))
        if unknown:
            raise InputError(f"unknown setting(s) {unknown}; known: {known}")
        lw = d.pop("lwpr", {})
        if not isinstance(lw, dict):
            raise InputError(f"lwpr must be an object of LWPR hyperparameters, got {checks.shown(lw)}")
        return cls(lwpr={**LWPR_DEFAULTS, **lw}, **d)

    @classmethod
    def from_json(cls, path: str | None, overrides: dict | None = None) -> Settings:
        """Read a JSON file of overrides (None: the defaults), then apply ``overrides`` (e.g. a
        command line's ``--friction``) over the file's values, before the defaults that depend
        on them (omega) are resolved.

        Raises:
          InputError: naming the file, if it cannot be read, is not UTF-8 text or not JSON, or
            holds a bad setting.
        """
        d = {}
        if path is not None:
            try:
                with open(path, encoding="utf-8") as f:
                    d = json.load(f)
            except OSError as err:
                raise InputError(f"cannot read the settings file {path}: {err.strerror}"
                                 ) from None
            except UnicodeDecodeError as err:
                raise InputError(f"{path} is not UTF-8 text (JSON must be): byte "
                                 f"{err.object[err.start]:#04x} at offset {err.start}") from None
            except json.JSONDecodeError as err:
                raise InputError(f"{path} is not valid JSON: {err}") from None
        if overrides and isinstance(d, dict):
            d = {**d, **overrides}
        try:
            return cls.from_dict(d)
        except InputError as err:
            raise InputError(f"{path}: {err}" if path is not None else str(err)) from None

    def to_dict(self) -> dict:
        """JSON-serialisable fields."""
        return dataclasses.asdict(self)


LWPR_NAMES = ("init_D", "init_alpha", "penalty", "w_gen", "w_prune", "meta_rate", "init_lambda",
              "final_lambda", "tau_lambda", "init_S2", "add_threshold")
"""The hyperparameters a settings file may set in ``lwpr`` (`jlwpr.make_params`, less norms)."""


def _numeric(v) -> bool:
    """A real number, or a (nested) list of them."""
    if isinstance(v, list | tuple | np.ndarray):
        return len(v) > 0 and all(_numeric(x) for x in v)
    return checks.is_number(v)


def _positive(name: str, v) -> None:
    """`jlwpr`'s check of a finite number > 0, as an `InputError`."""
    try:
        checks.positive(name, v)
    except ValueError as err:
        raise InputError(str(err)) from None


def _integer(name: str, v, lo: int) -> None:
    """`jlwpr`'s check of a whole number >= ``lo``, as an `InputError`."""
    try:
        checks.whole(name, v, lo)
    except ValueError as err:
        raise InputError(str(err)) from None


def normalisation(traj, tau_peak) -> tuple[np.ndarray, np.ndarray]:
    """(norm_in (3n,), norm_out (n,)) from the slow task (module docstring)."""
    q, qd, qdd = (np.asarray(a) for a in (traj.q, traj.qd, traj.qdd))
    norm_in = np.concatenate(
        [
            np.maximum(np.ptp(q, 0), 0.05),
            np.maximum(np.abs(qd).max(0), 0.1),
            np.maximum(np.abs(qdd).max(0), 1.0),
        ]
    )
    norm_out = np.maximum(np.asarray(tau_peak), 0.1)
    return norm_in, norm_out


InitD = float | tuple[float, float, float]
"""init_D in the experiment, from the command line to `lwpr_params`: one width for every input
or one per block (q, qd, qdd), in the learner's normalised units; text ``0.5`` or ``2:50:0.5``
(`init_D_label`), in JSON a number or a list of three."""


def init_D_value(v) -> InitD:
    """The `InitD` of a number, of three numbers or of their text (``"0.5"``, ``"2:50:0.5"``).

    Raises:
      ValueError: on anything else.
    """
    d = v
    if isinstance(v, str):
        try:
            d = [float(x) for x in v.split(":")]
        except ValueError:
            raise ValueError(f"init_D values are numbers or q:qd:qdd, got {v!r}") from None
        d = d[0] if len(d) == 1 else d
    d = np.asarray(d, dtype=np.float64)
    if d.ndim == 0:
        return float(d)
    if d.shape == (3,):
        return tuple(float(x) for x in d)
    raise ValueError(f"init_D must be a scalar, 3 block values (q, qd, qdd) or their text "
                     f"q:qd:qdd, got {v!r}")


def init_D_label(v: InitD) -> str:
    """The text of an `InitD`: ``2:50:0.5`` for per-block values, ``0.5`` for a scalar."""
    if isinstance(v, list | tuple):
        return ":".join(f"{x:g}" for x in v)
    return f"{v:g}"


def expand_init_D(v: InitD, n: int = 6) -> np.ndarray:
    """The learner's diagonal init_D, (3n,): each block's value repeated over its n joints."""
    return np.repeat(np.broadcast_to(np.asarray(init_D_value(v)), (3,)), n)


def lwpr_params(settings: Settings, norm_in, norm_out, n: int = 6) -> jlwpr.LWPRParams:
    """The settings' LWPR hyperparameters, validated by `jlwpr.make_params` (diagonal metric).

    Raises:
      ValueError: on an invalid hyperparameter (before any tracing).
    """
    hyper = dict(settings.lwpr)
    hyper["init_D"] = expand_init_D(hyper["init_D"], n)
    return jlwpr.make_params(
        3 * n, n, diag_only=True, norm_in=np.asarray(norm_in), norm_out=np.asarray(norm_out),
        dtype=settings.dtype, kappa=settings.kappa, **hyper,
    )


#: RF slots per output a closed loop's learner starts with. Its passes over the slots read
#: only the live prefix (`jlwpr.LWPRConfig.live_prefix`), so a slot it does not use costs
#: memory (2.6 kB per output in float64), not time, while each size compiles the loop anew
#: (about a minute on 2 CPU cores): 4,096 holds the paper's priors through the full protocol
#: in one size (the full prior held 2,550 RFs per output, the gravity prior 3,500).
LOOP_CAPACITY = 4096

#: RF slots per output a sweep's learners start with (`sweeps.sweep`): a vmapped batch reads
#: every slot it allocates (its passes cannot skip per model), so it starts small and grows.
BATCH_CAPACITY = 1024


def init_lwpr(
    settings: Settings, norm_in=None, norm_out=None, n: int = 6, *, params=None,
    start: int | None = None,
) -> jlwpr.LWPRState:
    """An empty LWPR model for (q, qd, qdd) -> tau whose limits are the settings' sizes.

    It is allocated at the settings' active set and PLS depth and at most ``start`` slots per
    output (default `LOOP_CAPACITY`; a sweep's batch `BATCH_CAPACITY`); `sweeps.protocol.run_stage` (and a sweep, `sweeps.sweep.run_batch`)
    grows the capacity between chunks up to ``settings.capacity``. A run that cannot grow (one
    traced program) allocates the limits first (`jlwpr.growth.at_limits`). The active-set search is
    off: at the stops of the slow asterisk the RFs of many strokes meet, most of the index's
    blocks pass, `jlwpr` would switch it off after a few chunks at the price of more
    compilations of the loop, and with the prediction's cutoff 0 (every slot read) it saves
    too little where it is on (`benchmarks.bench_loop_search`, docs/growth.md).

    The hyperparameters are the settings' (`lwpr_params`), or ``params`` (e.g. traced under
    ``jax.vmap`` in a sweep; then ``norm_in``/``norm_out`` are not needed).
    """
    if params is None:
        params = lwpr_params(settings, norm_in, norm_out, n)
    lw = jlwpr.init(
        3 * n,
        n,
        capacity_limit=settings.capacity,
        active_limit=settings.active_size,
        reg_limit=settings.max_reg,
        diag_only=True,
        linear_cache=True,  # the closed loop predicts over all RFs at every step (cutoff 0)
        params=params,
    )
    c = jlwpr.growth.at_limits(lw).config
    start = LOOP_CAPACITY if start is None else start
    return jlwpr.growth.resize(lw, capacity=max(lw.config.capacity, min(c.capacity, start)),
                        max_reg=c.max_reg, active_size=c.active_size, search_size=0)
