"""The closed loop at 400 Hz as one `lax.scan` (docs/experiment.md §5).

Each control step k (period ``dt_control``):

1. read q, qd from the plant; x* = (q, qd, qdd_d);
2. feed-forward: CT evaluates the prior model at x*; LWPR predicts at x* with
   `jlwpr.with_prior` (creating prior-initialised RFs where none is active, paper Fig. 1);
3. u = u_ff + K_p e + K_d e_dot, held (zero-order hold) for ``dt_control / dt_plant`` plant steps
   (an inner scan);
4. learning: LWPR is updated with this step's sample -> u (`sample_input`): ``sample="observed"``
   (default) at (q, qd, qdd_obs), ``sample="desired"`` at x* = (q, qd, qdd_d), the prediction's
   own query (docs/experiment.md §5). ``qdd_source="plant"``
   (default) takes qdd_obs from the plant's acceleration at (q, qd, u), the start of the hold (an
   ideal accelerometer: the brax or mjx plant's ``state.qdd`` of the first substep; the forward
   dynamics of the true robot for the native plant), so the sample is exact inverse dynamics of the plant;
   ``qdd_source="diff"`` uses the mean acceleration over the hold, (qd_{k+1} - qd_k) / dt_control.

Everything numeric (gains, the LWPR hyperparameters in ``state.lwpr.params``, the prior's
pseudo-count kappa among them, the controller's model) is an argument of the jitted ``run``; the switches
(controller, prior kind, mode, plant, step sizes) are a static `LoopConfig`. So
``jax.vmap(run, in_axes=(...))`` maps over hyperparameters (the brax and mjx plants are built
from the concrete true robot; the model may be traced).
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

import jlwpr
from dynamics.model import forward_dynamics
from dynamics.plant import brax_plant, mjx_plant, native_plant
from dynamics.priors import make_prior
from dynamics.robot import Robot
from sweeps.control import Gains, learner_input, pd
from sweeps.settings import SAMPLES

DT_CONTROL = 1.0 / 400.0  #: control and learning period (s): the paper's 400 Hz.
CONTROLLERS = ("ct", "lwpr")
PLANTS = ("brax", "native", "mjx")
#: The plants whose state carries ``.qdd``, the acceleration of its last step (brax's and mjx's
#: Euler step): the loop's ideal accelerometer reads it instead of recomputing it.
QDD_PLANTS = ("brax", "mjx")
_MAKERS = {"brax": brax_plant, "native": native_plant, "mjx": mjx_plant}


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """Static switches of a closed loop (hashable).

    Attributes:
      controller: ``"ct"`` (prior model + PD) or ``"lwpr"`` (LWPR + PD).
      prior: prior kind of `dynamics.make_prior` for LWPR (``full``, ``rbd``, ``gravity``,
        ``none``); CT always uses ``full``.
      mode: ``"taylor"`` (the paper) or ``"residual"``.
      plant: ``"brax"`` (the experiment's), ``"native"`` (RK4) or ``"mjx"`` (MuJoCo's MJX, the
        same step as brax).
      dt_control: control and learning period (s), `DT_CONTROL`.
      dt_plant: plant step (s), 5e-4.
      qdd_source: ``"plant"`` or ``"diff"`` (module docstring).
      learn: update LWPR online.
      cutoff: prediction cutoff on the activation.
      sample: the learning sample's acceleration, ``"observed"`` (q̈_obs) or ``"desired"``
        (q̈_d: the update's input is the prediction's x*), `sample_input`; `Settings.sample`.
        It does not enter `name` (one run has one reading; the tables' captions name it).
    """

    controller: str = "lwpr"
    prior: str = "full"
    mode: str = "taylor"
    plant: str = "brax"
    dt_control: float = DT_CONTROL
    dt_plant: float = 5e-4
    qdd_source: str = "plant"
    learn: bool = True
    cutoff: float = 0.0
    sample: str = "observed"

    def __post_init__(self):
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if self.plant not in PLANTS:
            raise ValueError(f"plant must be one of {PLANTS}, got {self.plant!r}")
        if self.qdd_source not in ("plant", "diff"):
            raise ValueError(f"qdd_source must be 'plant' or 'diff', got {self.qdd_source!r}")
        if self.sample not in SAMPLES:
            raise ValueError(f"sample must be one of {SAMPLES}, got {self.sample!r}")
        r = self.dt_control / self.dt_plant
        if abs(r - round(r)) > 1e-9 or round(r) < 1:
            raise ValueError("dt_control must be a whole multiple of dt_plant")

    @property
    def substeps(self) -> int:
        """Plant steps per control step."""
        return int(round(self.dt_control / self.dt_plant))

    @property
    def name(self) -> str:
        """A short label, e.g. ``lwpr-full``, ``lwpr-full-residual``, ``ct``."""
        if self.controller == "ct":
            return "ct"
        return f"lwpr-{self.prior}" + ("-residual" if self.mode == "residual" else "")


class LoopParams(NamedTuple):
    """Numeric parameters of the loop (array leaves, vmappable)."""

    gains: Gains


class LoopState(NamedTuple):
    """Carry of the closed loop."""

    plant: Any  #: the plant's state (.q, .qd).
    lwpr: Any  #: `jlwpr.LWPRState` (None for CT).
    t: jax.Array  #: () simulated time (s).


class Reference(NamedTuple):
    """Desired joint trajectory per control step: q_d, qd_d, qdd_d, each (T, n)."""

    q: jax.Array
    qd: jax.Array
    qdd: jax.Array


class StepLog(NamedTuple):
    """What the loop records per control step (stacked by the scan: (T, ...))."""

    q: jax.Array  #: (n,) position at the start of the step.
    qd: jax.Array  #: (n,) velocity at the start of the step.
    u: jax.Array  #: (n,) applied torque.
    u_ff: jax.Array  #: (n,) feed-forward part.
    qdd: jax.Array  #: (n,) observed acceleration of the learning sample (``qdd_source``).
    n_rfs: jax.Array  #: (n_out,) live RFs per output after the step (0 for CT).


def sample_input(sample: str, q, qd, qdd_obs, qdd_d) -> jax.Array:
    """The input of the learning sample of reading ``sample`` (`LoopConfig.sample`):
    (q, qd, qdd_obs) for ``observed``, (q, qd, qdd_d), the prediction's query x*, for
    ``desired``. Its target is the applied torque u."""
    return learner_input(q, qd, qdd_d if sample == "desired" else qdd_obs)


def make_plant(robot: Robot, cfg: LoopConfig):
    """The plant of ``cfg.plant`` for the (concrete) true robot."""
    return _MAKERS[cfg.plant](robot, cfg.dt_plant)


class ClosedLoop(NamedTuple):
    """A closed loop as pure functions (cf. ``dynamics.Plant``)."""

    init: Any  #: (q0, qd0, lwpr_state) -> LoopState.
    run: Any  #: jitted (model, params, state, ref) -> (state, StepLog): one scan over ref.
    config: LoopConfig
    plant: Any


def make_closed_loop(robot: Robot, cfg: LoopConfig) -> ClosedLoop:
    """Build the closed loop of ``cfg`` around the true robot ``robot``.

    Returns:
      A `ClosedLoop`: ``init(q0, qd0, lwpr_state)`` and the jitted
      ``run(model, params, state, ref) -> (state, log)`` whose scan runs over the rows of
      ``ref`` (a `Reference`, one row per control step).
    """
    plant = make_plant(robot, cfg)

    def init(q0, qd0, lwpr_state=None) -> LoopState:
        if cfg.controller == "lwpr" and lwpr_state is None:
            raise ValueError("an LWPR controller needs an initial jlwpr state")
        ps = plant.init(jnp.asarray(q0), jnp.asarray(qd0))
        return LoopState(plant=ps, lwpr=lwpr_state if cfg.controller == "lwpr" else None,
                         t=jnp.zeros((), ps.q.dtype))

    def run(model: Robot, params: LoopParams, state: LoopState, ref: Reference):
        full = make_prior(model, "full")
        if cfg.controller == "lwpr":
            learner = jlwpr.with_prior(None, make_prior(model, cfg.prior), mode=cfg.mode,
                                       fixed_sizes=True)

        def body(carry: LoopState, r):
            q_d, qd_d, qdd_d = r
            ps, lw = carry.plant, carry.lwpr
            q, qd = ps.q, ps.qd
            x = learner_input(q, qd, qdd_d)
            if cfg.controller == "ct":
                u_ff = full(x)
            else:
                lw, pred = learner.predict(lw, x, cutoff=cfg.cutoff)
                u_ff = pred.mean
            u = u_ff + pd(params.gains, q_d, qd_d, q, qd)
            ps1 = plant.step(ps, u)
            if cfg.plant in QDD_PLANTS:
                qdd_start = ps1.qdd  # forward dynamics at (q, qd, u), the first substep
            elif cfg.qdd_source == "plant":
                qdd_start = forward_dynamics(robot, q, qd, u)
            if cfg.substeps > 1:
                ps1, _ = jax.lax.scan(
                    lambda s, _: (plant.step(s, u), None), ps1, None,
                    length=cfg.substeps - 1,
                )
            if cfg.qdd_source == "plant":
                qdd_obs = qdd_start
            else:
                qdd_obs = (ps1.qd - qd) / cfg.dt_control
            if cfg.controller == "lwpr":
                if cfg.learn:
                    lw, _ = learner.update(lw, sample_input(cfg.sample, q, qd, qdd_obs, qdd_d),
                                           u)
                n_rfs = jlwpr.num_rfs(lw)
            else:
                n_rfs = jnp.zeros((robot.n,), jnp.int32)
            out = LoopState(plant=ps1, lwpr=lw, t=carry.t + cfg.dt_control)
            return out, StepLog(q=q, qd=qd, u=u, u_ff=u_ff, qdd=qdd_obs, n_rfs=n_rfs)

        return jax.lax.scan(body, state, (ref.q, ref.qd, ref.qdd))

    return ClosedLoop(init=init, run=jax.jit(run), config=cfg, plant=plant)
