"""Plants: the simulated robot as a pair of pure functions, ``init(q, qd) -> state`` and
``step(state, tau) -> state``, in the style of optax's ``GradientTransformation``.

Two plants share the interface (spec `experiment.md` section 2, `puma560.md` section 4):

- `native_plant`: classical RK4 on the forward dynamics of `dynamics` (RNEA + armature + viscous
  and asymmetric Coulomb friction), evaluated by an articulated-body algorithm that equals
  `dynamics.forward_dynamics` to ~1e-13 and is fast under jit on CPU.
- `brax_plant`: brax's generalized pipeline (semi-implicit Euler) on the MJCF of `dynamics.mjcf`
  with exact inertials; viscous friction is joint damping, armature is joint armature, and the
  asymmetric Coulomb term is subtracted from the commanded torque by us.

Both model the same continuous system,

    M(q) qdd = tau - C(q, qd) qd - G(q) - G^2 B qd - |G| Tc(sign qd),

with ``tau`` held constant over a step (zero-order hold) and ``M`` including the armature G^2 Jm.
Every state is a pytree exposing ``.q`` and ``.qd`` of shape (n,); ``init`` and ``step`` are pure,
jit-able, ``lax.scan``-able and ``vmap``-able over states. Nothing is jitted here: the caller jits.

Integration error (measured, `docs/plant_notes.md`): RK4 is 4th order where the right-hand side is
smooth; a step in which some qd_j changes sign integrates across the Coulomb jump and has a local
error O(dt * |G|(Tc+ - Tc-) / M_jj * dt) instead of O(dt^5), so a trajectory with finitely many
reversals has a global error O(dt) with a small constant; in sticking phases (|net torque|
below the Coulomb level) both plants chatter about qd = 0 with amplitude ~ dt |G| Tc / M_jj (no
stiction model, as in RTB). The brax plant is first order everywhere: error O(dt).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dynamics.robot import Robot, armature, friction_coefficients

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


def coulomb(robot: Robot, qd: jax.Array) -> jax.Array:
    """Joint-side Coulomb torque |G| Tc(sign qd): |G|Tc+ (qd > 0), |G|Tc- < 0 (qd < 0), 0 at 0.

    The Coulomb part of `dynamics.friction` (the torque needed to overcome it), (n,).
    """
    _, coulomb_pos, coulomb_neg = friction_coefficients(robot)
    return jnp.where(qd > 0, coulomb_pos, jnp.where(qd < 0, coulomb_neg, 0.0))


def native_plant(robot: Robot, dt: float = 5e-4, *, torque_limit=None) -> Plant:
    """The robot integrated by classical RK4 on `dynamics.forward_dynamics` (evaluated by `_aba`).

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
    """One RK4 step of `native_plant` (no checks; ``dt`` may be traced)."""

    def f(q, qd):
        return qd, _aba(robot, q, qd, tau)  # = dynamics.forward_dynamics, faster (see _aba)

    q, qd = state.q, state.qd
    k1q, k1v = f(q, qd)
    k2q, k2v = f(q + 0.5 * dt * k1q, qd + 0.5 * dt * k1v)
    k3q, k3v = f(q + 0.5 * dt * k2q, qd + 0.5 * dt * k2v)
    k4q, k4v = f(q + dt * k3q, qd + dt * k3v)
    return NativeState(
        q=q + (dt / 6.0) * (k1q + 2.0 * k2q + 2.0 * k3q + k4q),
        qd=qd + (dt / 6.0) * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
    )


def brax_system(robot: Robot, dt: float = 5e-4):
    """The brax ``System``: ``brax.io.mjcf.load_model(dynamics.mjcf.mj_model(robot, dt))``.

    Exact inertials (patched MjModel), joint damping G^2 B, armature G^2 Jm, motors with gear 1,
    Euler integrator. brax's "not maintained" warning is silenced.
    """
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
    iteration, warm-started from the previous step, which converges to machine precision here).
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


# ---------------------------------------------------------------------------------------------
# Articulated-body forward dynamics for the native plant.
#
# `dynamics.forward_dynamics` (mass matrix by n RNEA columns, then Cholesky) is exact but costs
# ~30 us per call inside a jitted scan on CPU and several hundred us per RK4 step, because XLA's CPU
# fusion duplicates the shared scalar subexpressions of the unrolled graph. The articulated-body
# algorithm below computes the same qdd in O(n), on scalars, with the structural zeros of the
# (concrete) robot folded at trace time (including cos(alpha) = 6e-17 for alpha = +-pi/2, taken as
# 0); it is ~5 us per call. Tested against
# `dynamics.forward_dynamics` to 1e-10 (tests/test_plant.py).
#
# Scalars are jax arrays or Python floats; Python 0.0 / 1.0 are folded while tracing.


def _is(x, c: float) -> bool:
    return isinstance(x, float) and x == c


def _mul(a, b):
    if _is(a, 0.0) or _is(b, 0.0):
        return 0.0
    if _is(a, 1.0):
        return b
    return a if _is(b, 1.0) else a * b


def _add(*xs):
    xs = [x for x in xs if not _is(x, 0.0)]
    out = xs[0] if xs else 0.0
    for x in xs[1:]:
        out = out + x
    return out


def _neg(a):
    return 0.0 if _is(a, 0.0) else -a


def _sub(a, b):
    return _add(a, _neg(b))


def _vadd(*vs):
    return tuple(_add(*c) for c in zip(*vs, strict=True))


def _vscale(s, x):
    return tuple(_mul(s, c) for c in x)


def _cross(a, b):
    return (
        _sub(_mul(a[1], b[2]), _mul(a[2], b[1])),
        _sub(_mul(a[2], b[0]), _mul(a[0], b[2])),
        _sub(_mul(a[0], b[1]), _mul(a[1], b[0])),
    )


def _dot(a, b):
    return _add(*(_mul(a[k], b[k]) for k in range(3)))


def _mv(a, x):
    return tuple(_add(*(_mul(a[i][k], x[k]) for k in range(3))) for i in range(3))


def _mm(a, b):
    return tuple(
        tuple(_add(*(_mul(a[i][k], b[k][j]) for k in range(3))) for j in range(3)) for i in range(3)
    )


def _tr(a):
    return tuple(tuple(a[j][i] for j in range(3)) for i in range(3))


def _madd(a, b):
    return tuple(tuple(_add(a[i][j], b[i][j]) for j in range(3)) for i in range(3))


def _msub(a, b):
    return tuple(tuple(_sub(a[i][j], b[i][j]) for j in range(3)) for i in range(3))


def _mscale(s, a):
    return tuple(tuple(_mul(s, x) for x in row) for row in a)


def _skew(p):
    return ((0.0, _neg(p[2]), p[1]), (p[2], 0.0, _neg(p[0])), (_neg(p[1]), p[0], 0.0))


def _outer(a, b, s):
    return tuple(tuple(_mul(_mul(a[i], b[j]), s) for j in range(3)) for i in range(3))


def _scalars(x):
    """Nested Python floats for a concrete array (foldable), else nested jax scalars."""
    try:
        return np.asarray(x, dtype=np.float64).tolist()
    except Exception:  # traced (e.g. a vmapped batch of robots)
        if x.ndim > 1:
            return [_scalars(x[i]) for i in range(x.shape[0])]
        return [x[i] for i in range(x.shape[0])]


def _aba(robot: Robot, q: jax.Array, qd: jax.Array, tau: jax.Array) -> jax.Array:
    """qdd = M(q)^{-1} (tau - h(q, qd)) with friction, by the articulated-body algorithm, (n,).

    Body frame B_i = DH frame_{i-1} Rz(theta_i) (the MJCF body of `dynamics.mjcf`), so joint i
    turns about z of B_i at its origin, S_i = (e_z, 0). Spatial vectors (angular; linear) in B_i.
    B_i in B_{i-1}: rotation E_i = Rx(alpha_{i-1}) Rz(theta_i), origin p_i = (a_{i-1}, 0, d_{i-1}).
    Link i's spatial inertia about B_i's origin: [[I_c + m c^ c^T, m c^], [m c^T, m 1]] with
    c = (a_i, 0, d_i) + Rx(alpha_i) r_i, I_c = Rx(alpha_i) I_i Rx(alpha_i)^T. Then (Featherstone):
    pass 1 velocities v_i, bias accelerations c_i = v_i x S_i qd_i and forces p_i = v_i x* I_i v_i;
    pass 2 (tip to base) U = I^A S, D = S^T U + G^2 Jm, u = tau_eff - S^T p^A,
    I^a = I^A - U U^T / D, p^a = p^A + I^a c + U u / D, accumulated into the parent;
    pass 3 a_i = X_i a_{i-1} + c_i, qdd_i = (u_i - U^T a_i) / D_i, a_i += S qdd_i, a_0 = (0, -g).
    tau_eff = tau - G^2 B qd - |G| Tc(sign qd).

    References:
      R. Featherstone, "Rigid Body Dynamics Algorithms", Springer 2008, ch. 7.
    """
    n = robot.n
    a, d, m = _scalars(robot.a), _scalars(robot.d), _scalars(robot.m)
    r, inertia, g = _scalars(robot.r), _scalars(robot.I), _scalars(robot.gravity)
    arm = _scalars(armature(robot))
    try:
        alpha = np.asarray(robot.alpha, dtype=np.float64)
        # cos(+-pi/2) = 6e-17 is folded to an exact 0 (halves the graph; a 1e-17 relative change)
        ca, sa = np.cos(alpha), np.sin(alpha)
        ca = np.where(np.abs(ca) < 1e-15, 0.0, ca).tolist()
        sa = np.where(np.abs(sa) < 1e-15, 0.0, sa).tolist()
    except Exception:
        ca, sa = _scalars(jnp.cos(robot.alpha)), _scalars(jnp.sin(robot.alpha))
    theta = q + robot.offset
    ct, st = jnp.cos(theta), jnp.sin(theta)
    viscous, _, _ = friction_coefficients(robot)
    tau = tau - viscous * qd - coulomb(robot, qd)

    links, rots, origins = [], [], []
    for i in range(n):
        rx = ((1.0, 0.0, 0.0), (0.0, ca[i], _neg(sa[i])), (0.0, sa[i], ca[i]))
        com = _vadd((a[i], 0.0, d[i]), _mv(rx, tuple(r[i])))
        i_com = _mm(_mm(rx, tuple(tuple(row) for row in inertia[i])), _tr(rx))
        cx = _skew(com)
        mi = m[i]
        blk_a = _madd(i_com, _mscale(mi, _mm(cx, _tr(cx))))
        blk_c = ((mi, 0.0, 0.0), (0.0, mi, 0.0), (0.0, 0.0, mi))
        links.append((blk_a, _mscale(mi, cx), blk_c))
        cal, sal = (1.0, 0.0) if i == 0 else (ca[i - 1], sa[i - 1])
        origins.append((0.0, 0.0, 0.0) if i == 0 else (a[i - 1], 0.0, d[i - 1]))
        c_, s_ = ct[i], st[i]
        rots.append(
            (
                (c_, _neg(s_), 0.0),
                (_mul(cal, s_), _mul(cal, c_), _neg(sal)),
                (_mul(sal, s_), _mul(sal, c_), cal),
            )
        )

    # pass 1: velocities, bias accelerations and bias forces
    w, vel = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)
    bias_acc, art, bias_f = [], [], []
    for i in range(n):
        et, p = _tr(rots[i]), origins[i]
        vel = _mv(et, _vadd(vel, _cross(w, p)))
        w = _mv(et, w)
        w = (w[0], w[1], _add(w[2], qd[i]))
        zq = (0.0, 0.0, qd[i])
        bias_acc.append((_cross(w, zq), _cross(vel, zq)))
        blk_a, blk_b, blk_c = links[i]
        hn = _vadd(_mv(blk_a, w), _mv(blk_b, vel))
        hf = _vadd(_mv(_tr(blk_b), w), _mv(blk_c, vel))
        bias_f.append((_vadd(_cross(w, hn), _cross(vel, hf)), _cross(w, hf)))
        art.append(links[i])

    # pass 2: articulated inertias, tip to base
    us_, ds_, rs_ = [None] * n, [None] * n, [None] * n
    for i in reversed(range(n)):
        blk_a, blk_b, blk_c = art[i]
        pn, pf = bias_f[i]
        ua, ul = (blk_a[0][2], blk_a[1][2], blk_a[2][2]), (blk_b[2][0], blk_b[2][1], blk_b[2][2])
        dd = _add(blk_a[2][2], arm[i])
        uu = _sub(tau[i], pn[2])
        us_[i], ds_[i], rs_[i] = (ua, ul), dd, uu
        if i == 0:
            break
        dinv = 1.0 / dd
        aa = _msub(blk_a, _outer(ua, ua, dinv))
        ba = _msub(blk_b, _outer(ua, ul, dinv))
        cc = _msub(blk_c, _outer(ul, ul, dinv))
        cw, cv = bias_acc[i]
        ud = _mul(uu, dinv)
        pan = _vadd(pn, _mv(aa, cw), _mv(ba, cv), _vscale(ud, ua))
        paf = _vadd(pf, _mv(_tr(ba), cw), _mv(cc, cv), _vscale(ud, ul))
        e, p = rots[i], origins[i]
        et = _tr(e)
        a1, b1, c1 = _mm(_mm(e, aa), et), _mm(_mm(e, ba), et), _mm(_mm(e, cc), et)
        px = _skew(p)  # shift the reference point from B_i's origin to B_{i-1}'s
        a2 = _madd(_msub(a1, _mm(b1, px)), _msub(_mm(px, _tr(b1)), _mm(_mm(px, c1), px)))
        b2 = _madd(b1, _mm(px, c1))
        ff = _mv(e, paf)
        fn = _vadd(_mv(e, pan), _cross(p, ff))
        pa_, pb_, pc_ = art[i - 1]
        art[i - 1] = (_madd(pa_, a2), _madd(pb_, b2), _madd(pc_, c1))
        qn, qf = bias_f[i - 1]
        bias_f[i - 1] = (_vadd(qn, fn), _vadd(qf, ff))

    # pass 3: accelerations, base to tip
    acc_w, acc_v = (0.0, 0.0, 0.0), (_neg(g[0]), _neg(g[1]), _neg(g[2]))
    qdd = []
    for i in range(n):
        et, p = _tr(rots[i]), origins[i]
        acc_v = _mv(et, _vadd(acc_v, _cross(acc_w, p)))
        acc_w = _mv(et, acc_w)
        acc_w, acc_v = _vadd(acc_w, bias_acc[i][0]), _vadd(acc_v, bias_acc[i][1])
        ua, ul = us_[i]
        qdd_i = (rs_[i] - _dot(ua, acc_w) - _dot(ul, acc_v)) / ds_[i]
        qdd.append(qdd_i)
        acc_w = (acc_w[0], acc_w[1], _add(acc_w[2], qdd_i))
    return jnp.stack(qdd)
