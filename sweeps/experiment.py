"""The experiment's fixed parts, built once from `Settings` (docs/experiment.md §2–§5).

The true robot (the plant: RTB's Puma with the friction reading ``settings.friction``,
`dynamics.with_friction`), the controller's model (`dynamics.perturb` by ``model_scale``, so the
priors and CT carry the same reading with the same +10 % error on friction as on inertia), the
slow and fast asterisk in joint space at 400 Hz, the learner's normalisation (from the slow task)
and the PD gains. Shared by `sweeps.paper`, `sweeps.calibrate` and the sweeps (`sweeps.sweep`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

import dynamics
from dynamics.robot import Robot
from sweeps.closed_loop import DT_CONTROL, LoopParams, Reference
from sweeps.control import Gains, default_gains
from sweeps.settings import Settings, normalisation
from sweeps.trajectory import SPEEDS, JointTrajectory, TaskPath, cycle_time, joint_trajectory

STAGES = ("slow", "fast")


class Experiment(NamedTuple):
    """Everything the closed loops of one experiment share."""

    settings: Settings
    robot: Robot  #: the true robot (the plant), with the settings' friction reading.
    model: Robot  #: the controller's model and the learner's prior.
    traj: dict[str, JointTrajectory]  #: stage -> one cycle of the joint trajectory.
    paths: dict[str, TaskPath]  #: stage -> one cycle of the task-space path.
    refs: dict[str, Reference]  #: stage -> the loop's reference (one cycle).
    t_cycle: dict[str, float]  #: stage -> cycle time (s).
    norm_in: np.ndarray  #: (18,) learner input scaling.
    norm_out: np.ndarray  #: (6,) learner output scaling.
    gains: Gains

    def loop_params(self) -> LoopParams:
        """The loop's numeric parameters (the learner's are in its state)."""
        return LoopParams(gains=self.gains)


def experiment(settings: Settings | None = None) -> Experiment:
    """Build the `Experiment` of ``settings`` (default: `Settings()`)."""
    settings = Settings() if settings is None else settings
    robot = dynamics.with_friction(dynamics.puma560(), settings.friction)
    model = dynamics.perturb(robot, scale=settings.model_scale)
    traj, paths, refs, t_cycle = {}, {}, {}, {}
    for stage in STAGES:
        traj[stage], paths[stage] = joint_trajectory(robot, SPEEDS[stage], DT_CONTROL)
        refs[stage] = Reference(traj[stage].q, traj[stage].qd, traj[stage].qdd)
        t_cycle[stage] = cycle_time(SPEEDS[stage])
    slow = traj["slow"]
    tau = jax.vmap(lambda a, b, c: dynamics.inverse_dynamics(model, a, b, c))(
        slow.q, slow.qd, slow.qdd
    )
    norm_in, norm_out = normalisation(slow, np.abs(np.asarray(tau)).max(0))
    gains = default_gains(model, slow.q[0], omega=settings.omega, zeta=settings.zeta)
    return Experiment(settings, robot, model, traj, paths, refs, t_cycle, norm_in, norm_out, gains)
