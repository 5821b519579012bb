"""Prior models of the inverse dynamics as functions of the learner's input x = (q, qd, qdd).

These are the "known dynamics" of the paper (docs/experiment.md §3): pure JAX functions
x -> tau, (3n,) -> (n,), that the learner differentiates with `jax.jacfwd`/`jax.jacrev` to
initialise its receptive fields from the first-order Taylor expansion (paper eq. 8): the
prior a `jlwpr` learner takes.
Their friction is the robot's (its reading of eq. 9: `dynamics.with_friction`).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from dynamics.friction import friction
from dynamics.model import gravity, inverse_dynamics
from dynamics.rnea import rnea
from dynamics.robot import Robot

PRIOR_KINDS = ("full", "rbd", "gravity", "friction", "none")


def split_x(robot: Robot, x) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Split x = (q, qd, qdd), (3n,), into its three joint vectors."""
    x = jnp.asarray(x)
    n = robot.n
    if x.shape != (3 * n,):
        raise ValueError(f"x must have shape ({3 * n},) = (q, qd, qdd), got {x.shape}.")
    return x[:n], x[n : 2 * n], x[2 * n :]


def make_prior(robot: Robot, kind: str) -> Callable[[jax.Array], jax.Array] | None:
    """The prior of the given kind, built from a (typically perturbed) robot.

    Kinds:
      ``full``: M(q) qdd + C(q, qd) qd + G(q) + tau_f(qd), rigid body + armature + friction.
      ``rbd``: the same without friction.
      ``gravity``: G(q) only, the paper's partial knowledge (Table 2).
      ``friction``: tau_f(qd) only (for ablations).
      ``none``: no prior (plain LWPR); returns None.

    Returns:
      A pure function x -> tau, (3n,) -> (n,), or None for ``none``.
    """
    if kind not in PRIOR_KINDS:
        raise ValueError(f"prior kind must be one of {PRIOR_KINDS}, got {kind!r}.")
    if kind == "none":
        return None
    models = {
        "full": lambda q, qd, qdd: inverse_dynamics(robot, q, qd, qdd),
        "rbd": lambda q, qd, qdd: rnea(robot, q, qd, qdd),
        "gravity": lambda q, qd, qdd: gravity(robot, q),
        "friction": lambda q, qd, qdd: friction(robot, qd),
    }
    model = models[kind]

    def prior(x: jax.Array) -> jax.Array:
        return model(*split_x(robot, x))

    prior.__name__ = f"{kind}_prior"
    prior.__doc__ = f"The {kind!r} prior of a robot: x = (q, qd, qdd), (3n,) -> tau, (n,)."
    return prior
