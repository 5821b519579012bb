"""The Puma 560 (and any standard-DH revolute chain) in JAX: kinematics, dynamics and plants.

All functions are pure, jit-able, vmappable over states and over robots, and differentiable.
They are meant for float64: enable it with ``jax.config.update("jax_enable_x64", True)`` before
creating a robot (this package never flips it for you).
"""

from dynamics.friction import coulomb, friction
from dynamics.kinematics import fkine, link_frames
from dynamics.model import bias_forces, forward_dynamics, gravity, inverse_dynamics, mass_matrix
from dynamics.plant import (
    MjxState,
    NativeState,
    Plant,
    brax_plant,
    brax_system,
    mjx_plant,
    mjx_system,
    native_plant,
    rollout,
)
from dynamics.priors import PRIOR_KINDS, make_prior, split_x
from dynamics.rnea import rnea
from dynamics.robot import (
    FRICTION_READINGS,
    Robot,
    armature,
    friction_coefficients,
    perturb,
    puma560,
    with_friction,
)
from dynamics.streams import sum_of_sines_stream

__all__ = [
    "MjxState",
    "NativeState",
    "Plant",
    "brax_plant",
    "brax_system",
    "coulomb",
    "mjx_plant",
    "mjx_system",
    "native_plant",
    "rollout",
    "PRIOR_KINDS",
    "make_prior",
    "split_x",
    "FRICTION_READINGS",
    "Robot",
    "armature",
    "bias_forces",
    "fkine",
    "forward_dynamics",
    "friction",
    "friction_coefficients",
    "gravity",
    "inverse_dynamics",
    "link_frames",
    "mass_matrix",
    "perturb",
    "puma560",
    "rnea",
    "sum_of_sines_stream",
    "with_friction",
]
