"""Checks of what a caller gives: scalar values, sizes, dtypes and the data of a sample or a
stream (shared by `jlwpr` and `sweeps`; each raises ValueError naming the value)."""

from __future__ import annotations

import math
import numbers
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np


class Dims(Protocol):
    """What the checks of a sample read from a model's config (`LWPRConfig`)."""

    n_in: int  #: input dimension N.
    n_out: int  #: number of outputs.


def is_tracer(x: Any) -> bool:
    """Whether ``x`` is a JAX tracer (a value inside ``jit``/``vmap``, not known yet)."""
    return isinstance(x, jax.core.Tracer)


def shown(v: Any) -> str:
    """``v`` and its type, as an error message shows what it got: ``'400' (a str)``."""
    return f"{v!r} (a {type(v).__name__})"


def is_number(v: Any) -> bool:
    """Whether ``v`` is a real number (not a bool, a string or an array)."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool)


def is_whole(v: Any, lo: int | None = None) -> bool:
    """Whether ``v`` is an integer (not a bool), and at least ``lo`` where given."""
    ok = isinstance(v, numbers.Integral) and not isinstance(v, bool)
    return ok and (lo is None or v >= lo)


def is_positive(x: float) -> bool:
    """Whether the number ``x`` is finite and > 0."""
    return math.isfinite(x) and x > 0


def positive(name: str, v: Any) -> float:
    """``v`` as a finite number > 0, or ValueError naming ``name``."""
    if not is_number(v):
        raise ValueError(f"{name} must be a number, got {shown(v)}")
    if not is_positive(v):
        raise ValueError(f"{name} must be finite and > 0, got {v}")
    return float(v)


def whole(name: str, v: Any, lo: int) -> int:
    """``v`` as a whole number >= ``lo``, or ValueError naming ``name``."""
    if not is_whole(v):
        raise ValueError(f"{name} must be a whole number, got {shown(v)}")
    if v < lo:
        raise ValueError(f"{name} must be >= {lo}, got {v}")
    return int(v)


def check_size(name: str, v: Any, lo: int) -> int:
    """``v`` as a size (an integer >= ``lo``, not a bool), or ValueError naming ``name``."""
    if not is_whole(v, lo):
        raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


def real_array(name: str, v: Any) -> np.ndarray:
    """``v`` as a float64 array, or ValueError naming ``name`` if it is not real numbers."""
    if isinstance(v, str | bytes):
        raise ValueError(f"{name} must be a number, got the string {v!r}")
    a = np.asarray(v)
    if a.dtype.kind not in "iuf":
        what = "booleans" if a.dtype.kind == "b" else f"dtype {a.dtype}"
        raise ValueError(f"{name} must be a real number or array of them, got {what}: {v!r}")
    return a.astype(np.float64)


def scalar(name: str, v: Any, lo: float, hi: float, lo_open: bool, hi_open: bool) -> float:
    """``v`` as a finite real scalar in the interval from ``lo`` to ``hi`` (each end open or
    closed), or ValueError naming ``name``."""
    a = real_array(name, v)
    if a.shape != ():
        raise ValueError(f"{name} must be a scalar, got shape {a.shape}")
    x = float(a)
    if not math.isfinite(x):
        raise ValueError(f"{name} must be finite, got {x}")
    bad_lo = x <= lo if lo_open else x < lo
    bad_hi = x >= hi if hi_open else x > hi
    if bad_lo or bad_hi:
        lb = "(" if lo_open else "["
        rb = ")" if hi_open else "]"
        raise ValueError(f"{name} must lie in {lb}{lo}, {hi}{rb}, got {x}")
    return x


def positive_vector(name: str, v: Any, n: int) -> np.ndarray:
    """``v`` (a scalar, broadcast, or shape (n,)) as a float64 (n,) vector, finite and > 0, or
    ValueError naming ``name``."""
    a = real_array(name, v)
    if a.ndim == 0:
        a = np.full((n,), float(a))
    if a.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"{name} must be finite and > 0, got {a}")
    return a


#: The dtypes the learner runs in. float16 and bfloat16 cannot: init_S2 (1e-10) and the 1e-10
#: floors of the statistics round to 0 there, so every prediction is 0/0 = NaN.
DTYPES = ("float32", "float64")


def check_dtype(dtype: Any) -> np.dtype:
    """The state dtype ``dtype`` (None: JAX's default float), or ValueError with the reason.

    Accepted: float32, and float64 when JAX's x64 mode is on (otherwise JAX would silently make
    every array float32).
    """
    dt = jnp.dtype(jnp.result_type(float)) if dtype is None else jnp.dtype(dtype)
    if dt.name in DTYPES:
        if dt.itemsize == 8 and not jax.config.jax_enable_x64:
            raise ValueError(
                "dtype float64 needs JAX's x64 mode, which is off: enable it first "
                "(jax.config.update('jax_enable_x64', True), or dynamics.runtime.configure())"
            )
        return dt
    if jnp.issubdtype(dt, jnp.floating):
        why = (f"{dt} is too narrow: init_S2 = 1e-10 and the 1e-10 floors of the statistics "
               "round to 0, and every prediction would be NaN")
    elif jnp.issubdtype(dt, jnp.complexfloating):
        why = "LWPR is defined for real data"
    else:
        why = f"{dt} is not a float dtype"
    raise ValueError(f"dtype must be one of {DTYPES}, got {dt}: {why}")


def check_input_array(name: str, x: Any) -> None:
    """Raise ValueError if ``x`` (an array, tracer or nested list) is not real numeric data.

    Complex data would otherwise be cast to the state's float dtype, silently dropping the
    imaginary part; strings and objects would fail deep inside JAX. Checks only the dtype, so
    it costs nothing under ``jit`` (call it before converting ``x``).
    """
    dt = x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype
    dt = np.dtype(dt)
    if jnp.issubdtype(dt, jnp.complexfloating):
        raise ValueError(f"{name} must be real, got complex data (dtype {dt})")
    if dt.kind not in "biuf" and not jnp.issubdtype(dt, jnp.floating):
        raise ValueError(f"{name} must be a real numeric array, got dtype {dt}")


def sample_bound(dtype: Any) -> float:
    """The largest magnitude a normalised input or target may have: √max / 2¹⁶ of the dtype
    (2.8e14 in float32, 2.0e149 in float64), so that its square, summed over an RF's memory
    (≲ 1/(1 − λ)) and times the metric's rates, stays finite."""
    return float(np.sqrt(np.finfo(np.dtype(dtype)).max)) * 2.0**-16


def within_bound(v: jax.Array) -> jax.Array:
    """Whether every entry of ``v`` is finite and within `sample_bound` (a scalar bool)."""
    return jnp.all(jnp.abs(v) <= sample_bound(v.dtype))


def as_input(cfg: Dims, x: Any, dtype: Any) -> jax.Array:
    """One raw input x as a (n_in,) array of the state's dtype, or ValueError."""
    check_input_array("x", x)
    x = jnp.asarray(x, dtype)
    if x.shape != (cfg.n_in,):
        raise ValueError(f"x must have shape ({cfg.n_in},), got {x.shape}")
    return x


def as_sample(cfg: Dims, x: Any, y: Any, dtype: Any) -> tuple[jax.Array, jax.Array]:
    """One sample as arrays x (n_in,), y (n_out,) (a scalar y for n_out = 1), or ValueError."""
    x = as_input(cfg, x, dtype)
    check_input_array("y", y)
    y = jnp.asarray(y, dtype)
    if y.ndim == 0 and cfg.n_out == 1:
        y = y[None]
    if y.shape != (cfg.n_out,):
        raise ValueError(f"y must have shape ({cfg.n_out},), got {y.shape}")
    return x, y


def as_stream(cfg: Dims, X: Any, Y: Any, dtype: Any) -> tuple[jax.Array, jax.Array]:
    """A stream as arrays X (T, n_in), Y (T, n_out) (Y (T,) for n_out = 1), or ValueError."""
    check_input_array("X", X)
    check_input_array("Y", Y)
    X, Y = jnp.asarray(X, dtype), jnp.asarray(Y, dtype)
    if Y.ndim == 1:
        Y = Y[:, None]
    if X.ndim != 2 or X.shape[1:] != (cfg.n_in,) or Y.shape != (X.shape[0], cfg.n_out):
        raise ValueError(
            f"X must have shape (T, {cfg.n_in}) and Y (T, {cfg.n_out}); got shapes {X.shape} "
            f"and {Y.shape}"
        )
    return X, Y


def check_cutoff(cutoff: Any) -> None:
    """Raise ValueError unless a concrete prediction ``cutoff`` lies in [0, 1) (an activation
    is at most 1, so a cutoff of 1 or more, or NaN, would ignore every RF and predict 0);
    a traced one passes (it is a sweep's value)."""
    if is_tracer(cutoff):
        return
    scalar("cutoff", cutoff, 0.0, 1.0, False, True)
