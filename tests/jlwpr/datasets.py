"""Shared data protocols of the LWPR tests (docs/algorithm.md §7); no tests here."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import jlwpr


def cross(X: np.ndarray) -> np.ndarray:
    """The 2-D cross function of docs/algorithm.md §7."""
    x1, x2 = X[..., 0], X[..., 1]
    return np.maximum.reduce(
        [np.exp(-10 * x1**2), np.exp(-50 * x2**2), 1.25 * np.exp(-5 * (x1**2 + x2**2))]
    )


def cross_grid() -> tuple[np.ndarray, np.ndarray]:
    """The noise-free 41×41 test grid on [−1, 1]² and its targets."""
    g = np.linspace(-1.0, 1.0, 41)
    G = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    return G, cross(G)


CONFIGS = {
    # matlab/test_lwpr_2D.m
    "A": dict(
        init_D=25.0, init_alpha=250.0, w_gen=0.2, diag_only=False, meta=True, meta_rate=250.0
    ),
    # example_c/cross.c
    "B": dict(init_D=50.0, init_alpha=250.0, w_gen=0.2),
}
CONFIGS["C"] = CONFIGS["A"]

# docs/algorithm.md §7: (nMSE mean, sd, #RF mean, sd)
REFERENCE = {
    "A": (0.037, 0.008, 39.6, 2.9),
    "B": (0.023, 0.002, 56.0, 2.8),
    "C": (0.020, 0.003, 50.4, 1.9),
}


def cross_data(config: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Training stream of config A (500 pts × 20 epochs), B (20k, U(±0.05)) or C (20k, N(0, 0.1²))."""
    rng = np.random.default_rng(seed)
    if config == "A":
        X = rng.uniform(-1, 1, (500, 2))
        Y = cross(X) + 0.1 * rng.standard_normal(500)
        idx = np.concatenate([rng.permutation(500) for _ in range(20)])
        return X[idx], Y[idx]
    X = rng.uniform(-1, 1, (20000, 2))
    if config == "B":
        return X, cross(X) + rng.uniform(-0.05, 0.05, 20000)
    return X, cross(X) + 0.1 * rng.standard_normal(20000)


def fit_seeds(config: str, seeds, dtype=jnp.float64, capacity: int = 128, **extra):
    """Fit one learner per seed, vmapped over the seeds; returns the stacked final states."""
    s0 = jlwpr.init(
        2, 1, capacity_limit=capacity, active_limit=32, dtype=dtype, **{**CONFIGS[config], **extra}
    )
    data = [cross_data(config, sd) for sd in seeds]
    X = jnp.asarray(np.stack([d[0] for d in data]), dtype)
    Y = jnp.asarray(np.stack([d[1] for d in data]), dtype)
    S0 = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (len(seeds),) + a.shape), s0)
    S, _ = jax.vmap(jlwpr.fit)(S0, X, Y)
    return S


def unstack(S, i: int):
    """The i-th learner of a vmapped state."""
    return jax.tree_util.tree_map(lambda a: a[i], S)


def nmse(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    return float(np.mean((y_true - y_pred) ** 2) / np.var(y_true))


def onedim_data(seed: int):
    """matlab/test_lwpr_1D.m: 500 pts on [0, 10], heteroscedastic noise 0.1·x·N(0,1), 20 epochs."""
    rng = np.random.default_rng(seed)
    X = 10 * rng.random(500)
    Y = 5 + onedim_f(X) + 0.1 * rng.standard_normal(500) * X
    idx = np.concatenate([rng.permutation(500) for _ in range(20)])
    return X[idx, None], Y[idx]


def onedim_f(x: np.ndarray) -> np.ndarray:
    return 10 * np.sin(7.8 * np.log(1 + x)) / (1 + 0.1 * x**2)
