"""Independent oracles built from the same DH parameters: the Robotics Toolbox and Pinocchio."""

from __future__ import annotations

import copy

import numpy as np


def rtb_puma(*, armature: bool = True, viscous: bool = True, coulomb: bool = True):
    """RTB's Puma560 with the chosen terms switched off (docs/robot.md §1 gotchas)."""
    import roboticstoolbox as rtb

    p = rtb.models.DH.Puma560()
    if not (viscous and coulomb):
        p = p.nofriction(coulomb=not coulomb, viscous=not viscous)
    if not armature:
        p = copy.deepcopy(p)
        for link in p.links:
            link.Jm = 0.0
    return p


def _rot_x(alpha):
    c, s = np.cos(alpha), np.sin(alpha)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def pinocchio_model(robot, *, armature: bool = True):
    """A Pinocchio model of a standard-DH revolute chain: RZ joints, link frames placed by DH.

    Joint i's frame is DH frame i-1 rotated by q_i; link i's COM and inertia (given in DH frame i)
    are mapped into it by Tz(d_i) Tx(a_i) Rx(alpha_i).
    """
    import pinocchio as pin

    a, d, alpha = (np.asarray(x) for x in (robot.a, robot.d, robot.alpha))
    m, r, inertia = np.asarray(robot.m), np.asarray(robot.r), np.asarray(robot.I)
    model = pin.Model()
    parent = 0
    placement = pin.SE3.Identity()
    for i in range(len(a)):
        parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"j{i + 1}")
        rot = _rot_x(alpha[i])
        trans = np.array([a[i], 0.0, d[i]])
        com = trans + rot @ r[i]
        body_inertia = pin.Inertia(float(m[i]), com, rot @ inertia[i] @ rot.T)
        model.appendBodyToJoint(parent, body_inertia, pin.SE3.Identity())
        placement = pin.SE3(rot, trans)
    model.gravity.linear = np.asarray(robot.gravity)
    if armature:
        model.armature = np.asarray(robot.G) ** 2 * np.asarray(robot.Jm)
    return model


def pinocchio_tool_placement(robot):
    """Placement of the last DH frame in the last joint's frame (for forward kinematics)."""
    import pinocchio as pin

    a, d, alpha = (float(np.asarray(x)[-1]) for x in (robot.a, robot.d, robot.alpha))
    return pin.SE3(_rot_x(alpha), np.array([a, 0.0, d]))
