"""The traced hyperparameters of an LWPR model, their defaults and validation (docs/algorithm.md
§2): `LWPRParams`, `make_params`, `check_params`, and the conversions of ``init_D`` and
``init_alpha`` to the metric's shape."""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .checks import check_dtype, is_tracer, positive_vector, real_array, scalar
from .config import LWPRConfig


class LWPRParams(NamedTuple):
    """Numeric hyperparameters of docs/algorithm.md §2, all array leaves (vmappable).

    Shapes: metric-shaped means (N,) for a diagonal metric, (N, N) for a full one.
    """

    init_D: jax.Array  #: D of new RFs, metric-shaped.
    init_M: jax.Array  #: Cholesky factor of init_D (D = MᵀM, M upper-triangular), metric-shaped.
    init_alpha: jax.Array  #: initial per-element learning rates of M, metric-shaped.
    penalty: jax.Array  #: smoothness penalty γ (used as γ/N), scalar.
    w_gen: jax.Array  #: create an RF if the max activation ≤ w_gen, scalar.
    w_prune: jax.Array  #: prune if the 2nd-largest activation > w_prune, scalar.
    meta_rate: jax.Array  #: IDBD rate, scalar.
    init_lambda: jax.Array  #: forgetting factor of new RFs / directions, scalar.
    final_lambda: jax.Array  #: asymptotic forgetting factor, scalar.
    tau_lambda: jax.Array  #: annealing rate of λ, scalar.
    init_S2: jax.Array  #: initial SSs2, scalar.
    add_threshold: jax.Array  #: ratio test for adding a PLS direction, scalar.
    norm_in: jax.Array  #: input scaling, (N,).
    norm_out: jax.Array  #: output scaling, (n_out,).
    kappa: jax.Array  #: pseudo-count κ of a model given to a new RF (prior, `add_rf`), scalar.
    metric_rate: jax.Array  #: learning rate of a named optax metric optimizer, scalar.


DEFAULTS: dict[str, Any] = dict(
    init_D=25.0,
    init_alpha=50.0,
    penalty=1e-6,
    w_gen=0.1,
    w_prune=1.0,
    meta_rate=250.0,
    init_lambda=0.999,
    final_lambda=0.99999,
    tau_lambda=0.9999,
    init_S2=1e-10,
    add_threshold=0.5,
    norm_in=1.0,
    norm_out=1.0,
    kappa=1.0,
    metric_rate=0.01,
)

def metric_from_init_D(init_D: Any, n_in: int, diag_only: bool) -> tuple[np.ndarray, np.ndarray]:
    """Validate ``init_D`` (scalar, (N,) or (N, N) SPD) and return (D, M) metric-shaped (float64).

    Raises:
      ValueError: if D is not finite, not positive / not symmetric positive definite, or (with
        ``diag_only``) not diagonal.
    """
    a = real_array("init_D", init_D)
    if a.ndim == 0 or a.ndim == 1:
        d = positive_vector("init_D", a, n_in)
        Dm = np.diag(d)
    elif a.shape == (n_in, n_in):
        if not np.all(np.isfinite(a)):
            raise ValueError("init_D must be finite")
        if not np.allclose(a, a.T, rtol=1e-10, atol=1e-12 * np.abs(a).max()):
            raise ValueError("init_D must be symmetric")
        Dm = 0.5 * (a + a.T)
        try:
            L = np.linalg.cholesky(Dm)
        except np.linalg.LinAlgError as err:
            raise ValueError("init_D must be symmetric positive definite") from err
        if np.any(np.diag(L) <= 0):
            raise ValueError("init_D must be symmetric positive definite")
        if diag_only and np.any(Dm - np.diag(np.diag(Dm)) != 0):
            raise ValueError("diag_only=True needs a diagonal init_D (or pass diag_only=False)")
    else:
        raise ValueError(f"init_D must be a scalar, ({n_in},) or ({n_in}, {n_in}); got {a.shape}")
    if diag_only:
        d = np.diag(Dm)
        return d, np.sqrt(d)
    M = np.linalg.cholesky(Dm).T  # upper-triangular, D = MᵀM
    return Dm, np.triu(M)


def alpha_from_init_alpha(init_alpha: Any, n_in: int, diag_only: bool) -> np.ndarray:
    """Validate ``init_alpha`` (scalar, (N,) for diagonal, or (N, N)) and return it metric-shaped."""
    a = real_array("init_alpha", init_alpha)
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"init_alpha must be finite and > 0, got {a}")
    if a.ndim == 0:
        return np.full((n_in,) if diag_only else (n_in, n_in), float(a))
    if a.shape == (n_in, n_in):
        return np.diag(a).copy() if diag_only else a
    if a.shape == (n_in,) and diag_only:
        return a
    raise ValueError(f"init_alpha has shape {a.shape}; expected a scalar, (N, N) or (N,) (diag)")


def make_params(
    n_in: int, n_out: int = 1, *, diag_only: bool = True, dtype: Any = None, **hyper: Any
) -> LWPRParams:
    """Validate the hyperparameters of docs/algorithm.md §2 and return them as an :class:`LWPRParams`.

    Args:
      n_in: input dimension N.
      n_out: number of outputs.
      diag_only: whether the metric is diagonal (decides the metric shapes).
      dtype: float dtype of the leaves (default: JAX's default float): float32, or float64
        with JAX's x64 mode on (`check_dtype`).
      **hyper: any of ``init_D`` (scalar, (N,) or SPD (N, N)), ``init_alpha``, ``penalty``,
        ``w_gen``, ``w_prune``, ``meta_rate``, ``init_lambda``, ``final_lambda``, ``tau_lambda``,
        ``init_S2``, ``add_threshold``, ``norm_in`` (scalar or (N,)), ``norm_out`` (scalar or
        (n_out,)), ``kappa`` (> 0, the pseudo-count of a given model) and ``metric_rate``
        (> 0, the rate of a named metric optimizer). Defaults are the reference's
        (``lwpr_init_model``).

    Returns:
      The validated parameters.

    Raises:
      ValueError: on an unknown name, a value that is not a real number (e.g. a string), a
        wrong shape, a non-finite value, a value out of range or a dtype the learner cannot run
        in (float16, bfloat16, integer, complex; float64 without x64).
    """
    unknown = set(hyper) - set(DEFAULTS)
    if unknown:
        raise ValueError(f"unknown LWPR hyperparameter(s): {sorted(unknown)}")
    h = {**DEFAULTS, **hyper}
    dt = check_dtype(dtype)
    D, M = metric_from_init_D(h["init_D"], n_in, diag_only)
    alpha = alpha_from_init_alpha(h["init_alpha"], n_in, diag_only)
    vals = dict(
        penalty=scalar("penalty", h["penalty"], 0.0, math.inf, False, True),
        w_gen=scalar("w_gen", h["w_gen"], 0.0, 1.0, True, True),
        w_prune=scalar("w_prune", h["w_prune"], 0.0, 1.0, True, False),
        meta_rate=scalar("meta_rate", h["meta_rate"], 0.0, math.inf, True, True),
        init_lambda=scalar("init_lambda", h["init_lambda"], 0.0, 1.0, True, False),
        final_lambda=scalar("final_lambda", h["final_lambda"], 0.0, 1.0, True, False),
        tau_lambda=scalar("tau_lambda", h["tau_lambda"], 0.0, 1.0, False, False),
        init_S2=scalar("init_S2", h["init_S2"], 0.0, math.inf, True, True),
        add_threshold=scalar("add_threshold", h["add_threshold"], 0.0, math.inf, True, True),
        kappa=scalar("kappa", h["kappa"], 0.0, math.inf, True, True),
        metric_rate=scalar("metric_rate", h["metric_rate"], 0.0, math.inf, True, True),
    )
    norm_in = positive_vector("norm_in", h["norm_in"], n_in)
    norm_out = positive_vector("norm_out", h["norm_out"], n_out)

    def arr(v: Any) -> jax.Array:
        return jnp.asarray(v, dtype=dt)

    return LWPRParams(
        init_D=arr(D),
        init_M=arr(M),
        init_alpha=arr(alpha),
        norm_in=arr(norm_in),
        norm_out=arr(norm_out),
        **{k: arr(v) for k, v in vals.items()},
    )


def check_params(params: LWPRParams, cfg: LWPRConfig) -> None:
    """Check shapes (always) and values (when concrete) of user-supplied params.

    Raises:
      ValueError: on a wrong shape or, for concrete leaves, an invalid value.
    """
    if not isinstance(params, LWPRParams):
        raise ValueError(f"params must be an LWPRParams, got {type(params).__name__}")
    ms = cfg.metric_shape
    want = dict(init_D=ms, init_M=ms, init_alpha=ms, norm_in=(cfg.n_in,), norm_out=(cfg.n_out,))
    for name, leaf in params._asdict().items():
        shape = tuple(jnp.shape(leaf))
        tail = want.get(name, ())
        if len(tail) and shape[len(shape) - len(tail) :] != tail:
            raise ValueError(f"params.{name} has shape {shape}; expected (..., {tail})")
    leaves = jax.tree_util.tree_leaves(params)
    check_dtype(jnp.result_type(params.w_gen))
    if any(is_tracer(x) for x in leaves):
        return  # traced (e.g. under vmap): values were validated by make_params
    if any(np.ndim(x) > len(want.get(k, ())) for k, x in params._asdict().items()):
        return  # a batch of params (for vmap): validate each by make_params beforehand
    p = {k: np.asarray(v, dtype=np.float64) for k, v in params._asdict().items()}
    p.pop("init_M")
    make_params(cfg.n_in, cfg.n_out, diag_only=cfg.diag_only, **p)
