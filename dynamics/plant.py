"""Plants: the simulated robot as a pair of pure functions, ``init(q, qd) -> state`` and
``step(state, tau) -> state``, in the style of optax's ``GradientTransformation``.

Three plants share the interface (docs/experiment.md §2, docs/robot.md §4):

- `native_plant`: classical RK4 on `dynamics.forward_dynamics` (RNEA model + armature + viscous
  and asymmetric Coulomb friction), which is evaluated in O(n) by the articulated-body algorithm
  of `dynamics.aba` and is fast under jit on CPU.
- `brax_plant`: brax's generalized pipeline (semi-implicit Euler) on the MJCF of `dynamics.mjcf`
  with exact inertials; viscous friction is joint damping, armature is joint armature, and the
  asymmetric Coulomb term is subtracted from the commanded torque by us. The experiment's
  default (docs/plant_notes.md).
- `mjx_plant`: MuJoCo's own JAX port, ``mujoco.mjx`` (``mjx.step``, Euler), on the same MJCF with
  the same Coulomb handling: the same semi-implicit Euler step as brax (equal to MuJoCo's C
  ``mj_step`` to round-off, to brax within brax's inexact M^-1), without brax (which is no
  longer maintained and pins ``mujoco<4``); the way out when brax goes.

All three model the same continuous system,

    M(q) qdd = tau - C(q, qd) qd - G(q) - G^2 B qd - |G| Tc(sign qd),

with ``tau`` held constant over a step (zero-order hold) and ``M`` including the armature G^2 Jm.
Every state is a pytree exposing ``.q`` and ``.qd`` of shape (n,); ``init`` and ``step`` are pure,
jit-able, ``lax.scan``-able and ``vmap``-able over states. Nothing is jitted here: the caller jits.

Integration error (measured, `docs/plant_notes.md`): RK4 is 4th order where the right-hand side is
smooth; a step in which some qd_j changes sign integrates across the Coulomb jump and has a local
error O(dt * |G|(Tc+ - Tc-) / M_jj * dt) instead of O(dt^5), so a trajectory with finitely many
reversals has a global error O(dt) with a small constant; in sticking phases (|net torque|
below the Coulomb level) both plants chatter about qd = 0 with amplitude ~ dt |G| Tc / M_jj (no
stiction model, as in RTB). The brax and mjx plants are first order everywhere: error O(dt).
"""

from __future__ import annotations

import contextlib
import io
import sys
import threading
import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dynamics.friction import coulomb
from dynamics.model import forward_dynamics
from dynamics.robot import Robot

PlantState = Any  # a pytree with fields .q (n,) and .qd (n,)


class Plant(NamedTuple):
    """A simulated robot as pure functions (cf. ``optax.GradientTransformation``)."""

    init: Callable[[jax.Array, jax.Array], PlantState]  #: (q (n,), qd (n,)) -> state.
    step: Callable[[PlantState, jax.Array], PlantState]  #: (state, tau (n,)) -> state after dt.
    dt: float  #: integration step (s), a static Python float.


class NativeState(NamedTuple):
    """State of `native_plant`."""

    q: jax.Array  #: (n,) joint positions (rad).
    qd: jax.Array  #: (n,) joint velocities (rad/s).


def _check_robot(robot: Robot, dt: float, torque_limit) -> tuple[float, jax.Array | None]:
    if robot.a.ndim != 1:
        raise ValueError(
            f"robot has batched parameters (shape {robot.a.shape}); build one plant per robot."
        )
    try:
        dt = float(dt)
    except Exception as err:
        raise ValueError("dt must be a concrete Python number (it is static).") from err
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number, got {dt}.")
    if torque_limit is not None:
        torque_limit = jnp.asarray(torque_limit, dtype=robot.a.dtype)
        if torque_limit.shape not in ((), (robot.n,)):
            raise ValueError(
                f"torque_limit must be a scalar or have shape ({robot.n},), "
                f"got {torque_limit.shape}."
            )
    return dt, torque_limit


def _check(name: str, x, n: int, dtype) -> jax.Array:
    x = jnp.asarray(x)
    if x.shape != (n,):
        hint = " (for a batch use jax.vmap)" if x.ndim > 1 else ""
        raise ValueError(f"{name} must have shape ({n},), got {x.shape}{hint}.")
    return x.astype(dtype)


def _check_state(state: PlantState, n: int, dtype) -> None:
    if not (hasattr(state, "q") and hasattr(state, "qd")):
        raise ValueError(f"state must have fields .q and .qd, got {type(state).__name__}.")
    for name in ("q", "qd"):
        _check(f"state.{name}", getattr(state, name), n, dtype)


def _saturate(tau: jax.Array, torque_limit: jax.Array | None) -> jax.Array:
    return tau if torque_limit is None else jnp.clip(tau, -torque_limit, torque_limit)


def native_plant(robot: Robot, dt: float = 5e-4, *, torque_limit=None) -> Plant:
    """The robot integrated by classical RK4 on `dynamics.forward_dynamics` (the ABA).

    With x = (q, qd), f(x) = (qd, FD(q, qd, tau)) and tau held over the step:

        k1 = f(x), k2 = f(x + dt/2 k1), k3 = f(x + dt/2 k2), k4 = f(x + dt k3),
        x' = x + dt/6 (k1 + 2 k2 + 2 k3 + k4).

    Global error O(dt^4) on smooth stretches, O(dt) across Coulomb reversals (module docstring).

    Args:
      robot: an unbatched `Robot` (n joints); closed over (for a batch of robots, vmap a function
        that builds the plant inside).
      dt: step (s); the experiment uses 5e-4.
      torque_limit: optional symmetric saturation |tau| <= limit, scalar or (n,); None (default) for
        none, as RTB.

    Returns:
      A `Plant` whose states are `NativeState`.
    """
    dt, torque_limit = _check_robot(robot, dt, torque_limit)
    n, dtype = robot.n, robot.a.dtype

    def init(q, qd) -> NativeState:
        return NativeState(q=_check("q", q, n, dtype), qd=_check("qd", qd, n, dtype))

    def step(state: NativeState, tau) -> NativeState:
        _check_state(state, n, dtype)
        tau = _saturate(_check("tau", tau, n, dtype), torque_limit)
        return _rk4_step(robot, dt, state, tau)

    return Plant(init=init, step=step, dt=dt)


def _rk4_step(robot: Robot, dt, state: NativeState, tau: jax.Array) -> NativeState:
    """One RK4 step of `native_plant` (no checks; ``dt`` may be traced).

    The four stages are one `lax.fori_loop` over (h_s, w_s) = (0, 1), (dt/2, 2), (dt/2, 2),
    (dt, 1): stage s evaluates k_s = f(x + h_s k_{s-1}) and adds w_s k_s to a running sum, in
    the same order as the unrolled formula (equal to it to round-off). One forward dynamics in
    the graph instead of four compiles 3-4x faster, and the loop body runs as its own XLA
    executor over small buffers, which XLA's CPU runtime executes sequentially: unrolled inside
    a `lax.scan` over a long torque sequence, the step's ~150 kernels were dispatched as a
    concurrent task graph, which cost more than their arithmetic (`docs/plant_notes.md`).
    """
    q, qd = state.q, state.qd
    h = jnp.asarray([0.0, 0.5, 0.5, 1.0], q.dtype) * dt
    w = jnp.asarray([1.0, 2.0, 2.0, 1.0], q.dtype)

    def stage(s, carry):
        kq, kv, sum_q, sum_v = carry
        kq, kv = qd + h[s] * kv, forward_dynamics(robot, q + h[s] * kq, qd + h[s] * kv, tau)
        return kq, kv, sum_q + w[s] * kq, sum_v + w[s] * kv

    zero = jnp.zeros_like(q)
    _, _, sum_q, sum_v = jax.lax.fori_loop(0, 4, stage, (zero, zero, zero, zero))
    return NativeState(q=q + (dt / 6.0) * sum_q, qd=qd + (dt / 6.0) * sum_v)


_MJX_IMPORT = threading.Lock()


def _import_mjx() -> None:
    """Import ``mujoco.mjx`` (which brax imports) without its two lines about the optional
    NVIDIA Warp backend ("Failed to import warp: ..."): mjx prints them whenever Warp is not
    installed, which is the normal case on a CPU. Any other output is passed through.

    Thread-safe: `sweeps.paper` builds plants in several threads at once, and
    ``redirect_stdout`` swaps the process-wide ``sys.stdout``; two overlapping swaps would
    leave it pointing at a dead buffer, silencing the rest of the run."""
    with _MJX_IMPORT:
        if "mujoco.mjx" in sys.modules:
            return
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            import mujoco.mjx  # noqa: F401
    for line in out.getvalue().splitlines():
        if not line.startswith(("Failed to import warp", "Failed to import mujoco_warp")):
            print(line)


def brax_system(robot: Robot, dt: float = 5e-4):
    """The brax ``System``: ``brax.io.mjcf.load_model(dynamics.mjcf.mj_model(robot, dt))``.

    Exact inertials (patched MjModel), joint damping G^2 B, armature G^2 Jm, motors with gear 1,
    Euler integrator. brax's "not maintained" warning and mjx's Warp messages are silenced.
    """
    _import_mjx()
    from brax.io import mjcf as brax_mjcf

    from dynamics.mjcf import mj_model

    model = mj_model(robot, dt)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Brax System", category=UserWarning)
        return brax_mjcf.load_model(model)


def brax_plant(robot: Robot, dt: float = 5e-4, *, torque_limit=None) -> Plant:
    """The robot simulated by brax's generalized pipeline (semi-implicit Euler).

    One step, with tau held and the actuator input ``act = tau - |G| Tc(sign qd_k)``:

        qdd_k   = M(q_k)^{-1} (act - C(q_k, qd_k) qd_k - G(q_k) - G^2 B qd_k)
        qd_k+1  = qd_k + dt qdd_k,        q_k+1 = q_k + dt qd_k+1

    (damping explicit: brax's default ``matrix_inv_iterations = 10`` keeps M^{-1} by Newton-Schulz
    iteration, warm-started from the previous step: exact at ``init``, then within about 5e-9
    of the forward dynamics relative to |qdd|, measured against `mjx_plant` and ``mj_step``).
    ``state.qdd`` after a step is qdd_k, the forward dynamics at the state before the step. First
    order: global error O(dt). Compiling a scan over this step takes ~10-20 s on CPU.

    Args:
      robot: an unbatched, concrete `Robot` (the MJCF is built from numbers at construction).
      dt: step (s); the experiment uses 5e-4.
      torque_limit: optional symmetric saturation, as in `native_plant`.

    Returns:
      A `Plant` whose states are ``brax.generalized.base.State`` (fields ``q, qd, qdd`` and brax's
      kinematic caches).
    """
    dt, torque_limit = _check_robot(robot, dt, torque_limit)
    _import_mjx()
    from brax.generalized import pipeline

    sys = brax_system(robot, dt)
    n, dtype = robot.n, robot.a.dtype

    def init(q, qd):
        return pipeline.init(sys, _check("q", q, n, dtype), _check("qd", qd, n, dtype))

    def step(state, tau):
        _check_state(state, n, dtype)
        tau = _saturate(_check("tau", tau, n, dtype), torque_limit)
        return _brax_step(robot, sys, state, tau)

    return Plant(init=init, step=step, dt=dt)


def _brax_step(robot: Robot, sys, state, tau: jax.Array):
    """One step of `brax_plant` (no checks; ``sys`` may be traced, e.g. its ``opt.timestep``)."""
    from brax.generalized import pipeline

    return pipeline.step(sys, state, tau - coulomb(robot, state.qd))


class MjxState(NamedTuple):
    """State of `mjx_plant`."""

    q: jax.Array  #: (n,) joint positions (rad).
    qd: jax.Array  #: (n,) joint velocities (rad/s).
    qdd: jax.Array  #: (n,) the acceleration used by the last step (zeros after ``init``).


def mjx_system(robot: Robot, dt: float = 5e-4):
    """``(model, data)``: ``mujoco.mjx.put_model(dynamics.mjcf.mj_model(robot, dt))`` and a
    blank ``mjx.make_data`` of it, both with MJX's JAX implementation (``impl="jax"``), float64
    where JAX's x64 is on. mjx's Warp messages are silenced."""
    _import_mjx()
    from mujoco import mjx

    from dynamics.mjcf import mj_model

    model = mjx.put_model(mj_model(robot, dt), impl="jax")
    return model, mjx.make_data(model, impl="jax")


def mjx_plant(robot: Robot, dt: float = 5e-4, *, torque_limit=None) -> Plant:
    """The robot simulated by MuJoCo's MJX (``mjx.step``, the Euler integrator).

    The same MJCF as `brax_plant` (joint damping G^2 B, armature G^2 Jm, motors with gear 1,
    ``eulerdamp`` disabled) and the same step: ``ctrl = tau - |G| Tc(sign qd_k)``, then

        qdd_k   = M(q_k)^{-1} (ctrl - C(q_k, qd_k) qd_k - G(q_k) - G^2 B qd_k)   (Cholesky)
        qd_k+1  = qd_k + dt qdd_k,        q_k+1 = q_k + dt qd_k+1

    ``state.qdd`` after a step is qdd_k (MuJoCo's ``qacc``), as brax's ``state.qdd``. It equals
    MuJoCo's C ``mj_step`` to round-off, and the brax plant to brax's Newton-Schulz M^{-1}
    (`docs/plant_notes.md`).

    The state holds only (q, qd, qdd): with contacts off nothing else of ``mjx.Data`` carries
    from one step to the next (the constraint solver's warm start has no constraints to serve),
    so each step fills a blank ``Data`` built once here, and a scan carries 18 numbers instead of
    brax's kinematic caches.

    Args:
      robot: an unbatched, concrete `Robot` (the MJCF is built from numbers at construction).
      dt: step (s); the experiment uses 5e-4.
      torque_limit: optional symmetric saturation, as in `native_plant`.

    Returns:
      A `Plant` whose states are `MjxState`.
    """
    dt, torque_limit = _check_robot(robot, dt, torque_limit)
    model, data = mjx_system(robot, dt)
    n, dtype = robot.n, robot.a.dtype

    def init(q, qd) -> MjxState:
        q, qd = _check("q", q, n, dtype), _check("qd", qd, n, dtype)
        return MjxState(q=q, qd=qd, qdd=jnp.zeros_like(qd))

    def step(state: MjxState, tau) -> MjxState:
        _check_state(state, n, dtype)
        tau = _saturate(_check("tau", tau, n, dtype), torque_limit)
        return _mjx_step(robot, model, data, state, tau)

    return Plant(init=init, step=step, dt=dt)


def _mjx_step(robot: Robot, model, data, state, tau: jax.Array) -> MjxState:
    """One step of `mjx_plant` (no checks; ``model`` may be traced, e.g. its
    ``opt.timestep``; ``data`` is a blank ``mjx.Data`` of it)."""
    from mujoco import mjx

    d = data.replace(qpos=state.q, qvel=state.qd, ctrl=tau - coulomb(robot, state.qd))
    d = mjx.step(model, d)
    return MjxState(q=d.qpos, qd=d.qvel, qdd=d.qacc)


def rollout(
    plant: Plant, state: PlantState, torques: jax.Array
) -> tuple[PlantState, tuple[jax.Array, jax.Array]]:
    """Open-loop rollout under a torque sequence, ``lax.scan`` of ``plant.step``.

    Args:
      plant: a `Plant`.
      state: the initial state.
      torques: (num_steps, n), one torque per step.

    Returns:
      ``(final_state, (q, qd))`` with q, qd (num_steps, n) after each step. Closed loops (a
      controller in the loop) belong to the experiments.
    """

    def body(s, tau):
        s = plant.step(s, tau)
        return s, (s.q, s.qd)

    return jax.lax.scan(body, state, torques)
