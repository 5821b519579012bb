"""The robot description: a serial chain of revolute joints in standard DH form, as a pytree.

Every field is an array, so a batch of robots (for example a set of perturbed models) is a `Robot`
whose leaves carry a leading batch axis and can be passed to `jax.vmap`. Conventions follow the
Robotics Toolbox for Python (`roboticstoolbox.models.DH.Puma560`, docs/robot.md §1).
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class Robot(NamedTuple):
    """Kinematic and dynamic parameters of an n-joint revolute serial chain (standard DH).

    Link i's frame sits at its distal end; ``^{i-1}A_i = Rz(q_i + offset_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``.
    Base and tool transforms are the identity.
    """

    a: jax.Array  #: (n,) link lengths a_i (m).
    d: jax.Array  #: (n,) link offsets d_i (m).
    alpha: jax.Array  #: (n,) link twists alpha_i (rad).
    offset: jax.Array  #: (n,) joint-angle offsets (rad).
    m: jax.Array  #: (n,) link masses (kg).
    r: jax.Array  #: (n, 3) centre of mass of link i in frame i (m).
    I: jax.Array  #: (n, 3, 3) link inertia about its COM, axes parallel to frame i (kg m^2).
    Jm: jax.Array  #: (n,) motor rotor inertia, motor side (kg m^2).
    G: jax.Array  #: (n,) gear ratio (signed).
    B: jax.Array  #: (n,) viscous friction, motor side (N m s/rad).
    Tc: jax.Array  #: (n, 2) Coulomb friction, motor side: [Tc+ (qd > 0), Tc- (qd < 0)], Tc- < 0.
    qlim: jax.Array  #: (n, 2) joint limits [lower, upper] (rad).
    gravity: jax.Array  #: (3,) gravity acceleration in the base frame (m/s^2).

    @property
    def n(self) -> int:
        """Number of joints (static: taken from the array shape)."""
        return self.a.shape[-1]


def _float_dtype():
    if jax.config.read("jax_enable_x64"):
        return jnp.float64
    warnings.warn(
        "dynamics is built for float64 (oracle parity to 1e-10) but jax_enable_x64 is off; "
        "the robot is created in float32. Enable it first with "
        "`jax.config.update('jax_enable_x64', True)`.",
        stacklevel=3,
    )
    return jnp.float32


def _deg(x):
    return np.deg2rad(np.asarray(x, dtype=np.float64))


def puma560() -> Robot:
    """The Puma 560 exactly as RTB's ``models.DH.Puma560()`` (docs/robot.md §1).

    Parameters after Armstrong, Khatib and Burdick (1986) and Corke and Armstrong-Helouvry (1994),
    with the 26.45 in pedestal (d_1 = 0.67183 m). Needs ``jax_enable_x64`` for float64.

    Returns:
      A `Robot` pytree of float64 arrays (n = 6).
    """
    inertia = np.zeros((6, 3, 3))
    diag = [
        (0.0, 0.35, 0.0),
        (0.13, 0.524, 0.539),
        (0.066, 0.086, 0.0125),
        (1.8e-3, 1.3e-3, 1.8e-3),
        (0.3e-3, 0.4e-3, 0.3e-3),
        (0.15e-3, 0.15e-3, 0.04e-3),
    ]
    for i, dg in enumerate(diag):
        inertia[i] = np.diag(dg)
    params = dict(
        a=[0.0, 0.4318, 0.0203, 0.0, 0.0, 0.0],
        d=[26.45 * 0.0254, 0.0, 0.15005, 0.4318, 0.0, 0.0],
        alpha=[np.pi / 2, 0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, 0.0],
        offset=np.zeros(6),
        m=[0.0, 17.4, 4.8, 0.82, 0.34, 0.09],
        r=[
            (0.0, 0.0, 0.0),
            (-0.3638, 0.006, 0.2275),
            (-0.0203, -0.0141, 0.070),
            (0.0, 0.019, 0.0),
            (0.0, 0.0, 0.0),
            (0.0, 0.0, 0.032),
        ],
        I=inertia,
        Jm=[200e-6, 200e-6, 200e-6, 33e-6, 33e-6, 33e-6],
        G=[-62.6111, 107.815, -53.7063, 76.0364, 71.923, 76.686],
        B=[1.48e-3, 0.817e-3, 1.38e-3, 71.2e-6, 82.6e-6, 36.7e-6],
        Tc=[
            (0.395, -0.435),
            (0.126, -0.071),
            (0.132, -0.105),
            (11.2e-3, -16.9e-3),
            (9.26e-3, -14.5e-3),
            (3.96e-3, -10.5e-3),
        ],
        qlim=_deg([(-160, 160), (-45, 225), (-225, 45), (-110, 170), (-100, 100), (-266, 266)]),
        gravity=[0.0, 0.0, -9.81],
    )
    dtype = _float_dtype()
    return Robot(
        **{k: jnp.asarray(np.asarray(v, dtype=np.float64), dtype=dtype) for k, v in params.items()}
    )


def friction_coefficients(robot: Robot) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Joint-side friction constants: (Vf = G^2 B, Cf+ = |G| Tc+, Cf- = |G| Tc-), each (n,)."""
    absg = jnp.abs(robot.G)
    return robot.G**2 * robot.B, absg * robot.Tc[..., 0], absg * robot.Tc[..., 1]


FRICTION_READINGS = ("rtb", "eq9", "none")
"""Readings of the paper's friction (eq. 9, tau_f = C_f sign(qd) + V_f qd; docs/experiment.md
§2): ``rtb``, RTB's ``rne`` convention, the motor-side constants seen at the joint through
the gears (V_f = G^2 B, C_f = |G| Tc: 25 N m of Coulomb friction on joint 1); ``eq9``, eq. 9 read
literally, RTB's B and Tc taken as joint-side constants as they stand (V_f = B, C_f = Tc, 60-80x
smaller at the joint); ``none``, no friction."""


def with_friction(robot: Robot, reading: str) -> Robot:
    """The robot whose friction is the given reading of eq. 9 (`FRICTION_READINGS`).

    The fields B and Tc stay motor-side constants, so everything built from a `Robot` (the
    plants, `dynamics.friction`, the priors, `perturb`) follows: ``rtb`` returns ``robot``
    unchanged; ``eq9`` sets B' = B / G^2 and Tc' = Tc / |G|, so that the joint-side constants
    (`friction_coefficients`) are G^2 B' = B and |G| Tc' = Tc (equal to round-off); ``none``
    sets B = Tc = 0. Armature (G^2 Jm) is not friction and is kept. Apply it to the nominal
    robot (`puma560`), before `perturb`: applying ``eq9`` twice divides twice.

    Raises:
      ValueError: on an unknown reading.
    """
    if not isinstance(reading, str) or reading not in FRICTION_READINGS:
        raise ValueError(f"friction reading must be one of {FRICTION_READINGS}, got {reading!r}.")
    if reading == "rtb":
        return robot
    if reading == "none":
        return robot._replace(B=jnp.zeros_like(robot.B), Tc=jnp.zeros_like(robot.Tc))
    absg = jnp.abs(robot.G)
    return robot._replace(B=robot.B / robot.G**2, Tc=robot.Tc / absg[..., None])


def armature(robot: Robot) -> jax.Array:
    """Joint-side rotor inertia G^2 Jm, (n,)."""
    return robot.G**2 * robot.Jm


_DYNAMIC_FIELDS = ("m", "I", "Jm", "B", "Tc")


def perturb(
    robot: Robot,
    *,
    scale: float | None = None,
    key: jax.Array | None = None,
    spread: float | None = None,
) -> Robot:
    """A model with errors in its dynamic parameters; kinematics (DH, COM positions) untouched.

    Either a systematic error, every link mass, inertia tensor, rotor inertia and friction constant
    multiplied by ``scale`` (the experiment's default model is ``scale=1.1``, docs/experiment.md
    §3), or a seeded random error: independent factors drawn uniformly from
    ``[1 - spread, 1 + spread]``, one per link mass, per link inertia tensor (the whole tensor, so it
    stays a valid inertia), per rotor inertia, per viscous constant and per Coulomb constant (Tc+ and
    Tc- separately).

    Args:
      robot: the nominal robot (unbatched).
      scale: systematic factor (> 0), one number; may be traced (under ``jit``/``vmap``, where
        its value is not checked).
      key: a PRNG key for the random variant; requires ``spread``.
      spread: relative half-width of the random factors, in [0, 1).

    Returns:
      The perturbed `Robot`. With a batch of keys, ``jax.vmap(lambda k: perturb(robot, key=k,
      spread=0.1))(keys)`` gives a batch of robots.
    """
    if (scale is None) == (key is None):
        raise ValueError("perturb: give exactly one of `scale` or `key` (with `spread`).")
    if scale is not None:
        if spread is not None:
            raise ValueError("perturb: `spread` is only used with `key`.")
        if isinstance(scale, str | bytes) or np.ndim(scale) != 0:
            raise ValueError(
                f"perturb: scale must be one number, got {scale!r}; for a batch of scales map "
                "over them: jax.vmap(lambda s: perturb(robot, scale=s))(jnp.asarray(scales))."
            )
        if isinstance(scale, jax.core.Tracer):  # under jit/vmap: its value is not known here
            scale = jnp.asarray(scale, robot.m.dtype)
        elif not np.isfinite(scale) or scale <= 0:
            raise ValueError(f"perturb: scale must be a positive finite number, got {scale}.")
        return robot._replace(**{f: getattr(robot, f) * scale for f in _DYNAMIC_FIELDS})
    if spread is None or not (0.0 <= float(spread) < 1.0):
        raise ValueError(f"perturb: `spread` in [0, 1) is required with `key`, got {spread}.")
    n = robot.n
    shapes = {"m": (n,), "I": (n, 1, 1), "Jm": (n,), "B": (n,), "Tc": (n, 2)}
    keys = jax.random.split(key, len(_DYNAMIC_FIELDS))
    dtype = robot.m.dtype
    factors = {
        f: jax.random.uniform(k, shapes[f], dtype, 1.0 - spread, 1.0 + spread)
        for f, k in zip(_DYNAMIC_FIELDS, keys, strict=True)
    }
    return robot._replace(**{f: getattr(robot, f) * factors[f] for f in _DYNAMIC_FIELDS})


def check_joint_vector(robot: Robot, name: str, x) -> jax.Array:
    """Return ``x`` as an array of shape (n,), or raise ValueError (checked on static shapes)."""
    x = jnp.asarray(x)
    n = robot.n
    if robot.a.ndim != 1:
        raise ValueError(
            f"robot has batched parameters (shape {robot.a.shape}); map over the batch with jax.vmap."
        )
    if x.shape != (n,):
        hint = " (for a batch of states use jax.vmap)" if x.ndim > 1 else ""
        raise ValueError(f"{name} must have shape ({n},), got {x.shape}{hint}.")
    if not jnp.issubdtype(x.dtype, jnp.floating) and not jnp.issubdtype(x.dtype, jnp.integer):
        raise ValueError(f"{name} must be a real array, got dtype {x.dtype}.")
    return x.astype(robot.a.dtype)
