"""The robot as a MuJoCo model: an MJCF generated from a `Robot`, compiled and patched exactly.

The chain (docs/robot.md §2 and §4): body i's frame is DH frame i-1 turned by
Rz(offset_i), with a hinge about its z axis at its origin, so the body's moving frame is
frame_{i-1} Rz(theta_i), theta_i = q_i + offset_i, and MuJoCo's ``qpos`` is exactly ``q``. Body i+1
sits at ``Tz(d_i) Tx(a_i) Rx(alpha_i) Rz(offset_{i+1})`` in body i, i.e. ``pos = (a_i, 0, d_i)``,
``quat = Rx(alpha_i) Rz(offset_{i+1})``. Link i's COM and inertia (given in DH frame i) map into
body coordinates through ``Tz(d_i) Tx(a_i) Rx(alpha_i)``:

    c_i = (a_i, 0, d_i) + Rx(alpha_i) r_i,        I_i^body = Rx(alpha_i) I_i Rx(alpha_i)^T
        = V diag(lambda) V^T   (eigen-decomposition: body_iquat = quat(V), body_inertia = lambda)

MuJoCo's compiler rejects inertias that break the triangle inequality (the Puma's links 1 and 3) and
massless moving bodies, so the XML carries a valid placeholder inertial and `mj_model` patches the
exact values into the compiled model (``body_mass, body_ipos, body_iquat, body_inertia``) and clears
the compiler's stale ``body_sameframe`` shortcut flags (``mj_setConst`` then recomputes them from
the patched values); the runtime does not re-check the inertias.

Joint-side viscous friction is joint ``damping = G^2 B``, rotor inertia is ``armature = G^2 Jm``;
one ``<motor gear="1">`` per joint, unlimited, so ``ctrl`` is the joint torque. Asymmetric Coulomb
friction cannot be expressed in MJCF (``frictionloss`` is symmetric and soft) and is left to the
caller (see `dynamics.plant`). One static non-colliding geom on the world body (brax needs a
geom), none on the links (their inertia is explicit), no contacts, no joint limits, Euler
integrator with explicit damping (``eulerdamp`` disabled: MuJoCo's ``mj_step`` then is the same
semi-implicit Euler as brax's generalized pipeline).
"""

from __future__ import annotations

import mujoco
import numpy as np

from dynamics.robot import Robot


def _concrete(robot: Robot) -> dict[str, np.ndarray]:
    """The robot's fields as float64 numpy arrays; ValueError for batched or traced robots."""
    try:
        fields = {k: np.asarray(v, dtype=np.float64) for k, v in robot._asdict().items()}
    except Exception as err:  # jax TracerArrayConversionError and friends
        raise ValueError(
            "the MJCF is built from concrete parameters: call it outside jit/vmap, "
            "on an unbatched robot."
        ) from err
    n = fields["a"].shape[-1]
    if fields["a"].ndim != 1:
        raise ValueError(
            f"robot has batched parameters (shape {fields['a'].shape}); pass one robot."
        )
    expected = {"r": (n, 3), "I": (n, 3, 3), "Tc": (n, 2), "qlim": (n, 2), "gravity": (3,)}
    for k, v in fields.items():
        shape = expected.get(k, (n,))
        if v.shape != shape:
            raise ValueError(f"robot.{k} must have shape {shape}, got {v.shape}.")
    return fields


def _rx(alpha: float) -> np.ndarray:
    c, s = np.cos(alpha), np.sin(alpha)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rz(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _quat(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix, w >= 0."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot, dtype=np.float64).reshape(9))
    return quat if quat[0] >= 0 else -quat


def _fmt(x) -> str:
    return " ".join(repr(float(v)) for v in np.atleast_1d(x))


def link_inertials(robot: Robot) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Link inertials in MuJoCo body coordinates, as the compiled model stores them.

    Args:
      robot: an unbatched, concrete `Robot` (n joints).

    Returns:
      ``(mass (n,), ipos (n, 3), iquat (n, 4), inertia (n, 3))``: mass, COM position in the body
      frame, orientation (w, x, y, z) of the principal axes in the body frame, principal moments.
      Works for any symmetric I, including physically inconsistent ones (the moments are then
      simply the eigenvalues; a negative eigenvalue is kept, since MuJoCo never re-checks).
    """
    p = _concrete(robot)
    n = p["a"].shape[0]
    ipos = np.zeros((n, 3))
    iquat = np.zeros((n, 4))
    moments = np.zeros((n, 3))
    for i in range(n):
        rot = _rx(p["alpha"][i])
        ipos[i] = np.array([p["a"][i], 0.0, p["d"][i]]) + rot @ p["r"][i]
        inertia_body = rot @ (0.5 * (p["I"][i] + p["I"][i].T)) @ rot.T
        lam, vec = np.linalg.eigh(inertia_body)
        if np.linalg.det(vec) < 0:
            vec[:, 0] = -vec[:, 0]
        moments[i] = lam
        iquat[i] = _quat(vec)
    return p["m"].copy(), ipos, iquat, moments


def mjcf_xml(robot: Robot, dt: float = 5e-4) -> str:
    """An MJCF model of the chain, with placeholder inertials (patch them with `mj_model`).

    Args:
      robot: an unbatched, concrete `Robot`.
      dt: the timestep written into ``<option>`` (s).

    Returns:
      The XML string. Body ``link{i}`` carries joint ``q{i}`` and motor ``tau{i}`` (i = 1..n).
    """
    p = _concrete(robot)
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number, got {dt}.")
    n = p["a"].shape[0]
    damping = p["G"] ** 2 * p["B"]
    armature = p["G"] ** 2 * p["Jm"]
    _, ipos, _, _ = link_inertials(robot)
    lines = [
        '<mujoco model="dh_chain">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{float(dt)!r}" integrator="Euler" gravity="{_fmt(p["gravity"])}">',
        '    <flag contact="disable" eulerdamp="disable"/>',
        "  </option>",
        "  <worldbody>",
        # brax's validate_model needs at least one geom; a static, non-colliding one in the world.
        '    <geom name="base" type="sphere" size="0.05" contype="0" conaffinity="0"/>',
    ]
    indent = "    "
    pos, rot = np.zeros(3), np.eye(3)
    for i in range(n):
        quat = _quat(rot @ _rz(p["offset"][i]))
        lines.append(f'{indent}<body name="link{i + 1}" pos="{_fmt(pos)}" quat="{_fmt(quat)}">')
        lines.append(
            f'{indent}  <joint name="q{i + 1}" type="hinge" axis="0 0 1" pos="0 0 0" '
            f'limited="false" damping="{float(damping[i])!r}" armature="{float(armature[i])!r}"/>'
        )
        # Placeholder (valid for the compiler, overwritten by mj_model): the real COM, unit inertia.
        lines.append(f'{indent}  <inertial pos="{_fmt(ipos[i])}" mass="1" diaginertia="1 1 1"/>')
        pos, rot = np.array([p["a"][i], 0.0, p["d"][i]]), _rx(p["alpha"][i])
        indent += "  "
    for _ in range(n):
        indent = indent[:-2]
        lines.append(f"{indent}</body>")
    lines.append("  </worldbody>")
    lines.append("  <actuator>")
    for i in range(n):
        lines.append(
            f'    <motor name="tau{i + 1}" joint="q{i + 1}" gear="1" ctrllimited="false"/>'
        )
    lines.append("  </actuator>")
    lines.append("</mujoco>")
    return "\n".join(lines) + "\n"


def mj_model(robot: Robot, dt: float = 5e-4) -> mujoco.MjModel:
    """The compiled MuJoCo model of `mjcf_xml` with the robot's exact inertials patched in.

    Patches ``body_mass, body_ipos, body_iquat, body_inertia`` from `link_inertials`, clears
    ``body_sameframe`` (and ``body_simple``, ``dof_simplenum``), whose compile-time shortcuts go
    stale after patching (docs/robot.md §2: 3.8 N m error otherwise), then recomputes the
    derived constants with ``mj_setConst`` (MuJoCo 4 re-derives ``body_sameframe`` there from the
    patched frames, which is then correct).

    Args:
      robot: an unbatched, concrete `Robot` (nominal or perturbed, consistent or not).
      dt: timestep (s).

    Returns:
      A ``mujoco.MjModel`` whose ``mj_inverse`` is RNEA + armature + viscous friction and whose
      ``mj_forward`` (with ``qfrc_applied`` = -Coulomb) is `dynamics.forward_dynamics`.
    """
    model = mujoco.MjModel.from_xml_string(mjcf_xml(robot, dt))
    mass, ipos, iquat, inertia = link_inertials(robot)
    model.body_mass[1:] = mass
    model.body_ipos[1:] = ipos
    model.body_iquat[1:] = iquat
    model.body_inertia[1:] = inertia
    model.body_sameframe[:] = 0
    model.body_simple[:] = 0
    model.dof_simplenum[:] = 0
    mujoco.mj_setConst(model, mujoco.MjData(model))
    return model
