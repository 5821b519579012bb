"""Hyperparameters (array leaves) and static configuration of an LWPR model (docs/algorithm.md §2, §8)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

KERNELS = ("gaussian", "bisquare")
PRUNE_RULES = ("narrower", "wider")


@dataclasses.dataclass(frozen=True)
class LWPRConfig:
    """Static shapes and switches of an LWPR model (hashable; a static pytree node).

    Changing any field recompiles; numeric hyperparameters live in :class:`LWPRParams`.

    Attributes:
      n_in: input dimension N.
      n_out: number of outputs (one independent RF set per output, docs/algorithm.md §1).
      capacity: K_max, the number of RF slots per output.
      max_reg: R_max, the number of PLS directions stored per RF (the reference allows N).
      diag_only: diagonal distance metric (D, M, alpha stored as (N,) vectors, O(N) kernels).
      meta: IDBD meta-learning of the metric learning rates (docs/algorithm.md §3.2c).
      update_D: adapt the distance metric at all.
      kernel: ``"gaussian"`` or ``"bisquare"`` (docs/algorithm.md §3.1).
      active_size: size of the static active set (top-k of the activations) that an update
        or a prediction visits; RFs beyond the ``active_size`` most active ones are ignored.
      prune: ``"narrower"`` (doc/Matlab rule, default) or ``"wider"`` (the C library's rule).
      metric_optimizer: ``"reference"`` (the reference's rule, default) or the name of an
        optax optimizer in `METRIC_OPTIMIZERS`, run at the rate ``metric_rate`` of
        :class:`LWPRParams` after the transient scaling (docs/algorithm.md §3.2c; `jlwpr._src.metric`). A
        name, not a callable: it hashes by value and a saved model records it.
      linear_cache: keep each RF's prediction as a linear model (``rf.lin``), so that a
        prediction without confidence is one pass over all slots. It pays where every step
        predicts over all RFs (cutoff 0, the closed loop) and costs the updates a little.
      capacity_limit: the most RF slots per output the model may grow to (None: no limit).
      reg_limit: the most PLS directions an RF may have (≤ N; the reference's R_max = N).
      active_limit: the largest active set the model may grow to (None: the capacity).
      search_size: candidates per output of the update's search for its active set (0: every
        update reads all slots; ``jlwpr._src.search``). The search is used where the capacity
        exceeds it.
      active_block: rows per block of the update's active set (0: the whole active set in
        one vectorised update). The first block of each output is always updated; the RFs
        with w > 0.001 beyond it are updated in blocks of this many rows, as many as the
        sample needs (a loop whose trip count follows the data; inside ``vmap`` it runs the
        batch's largest count and selects the store at every trip, so set 0 there).

    ``capacity``, ``max_reg`` and ``active_size`` are the allocated shapes; the three limits
    are the ceilings they may grow to between compiled chunks (`jlwpr.growth.resize`,
    ``docs/growth.md``). An RF refused, an active set saturated or a PLS direction withheld
    below its limit is a signal to grow; at the limit it is counted (``n_refused``,
    ``n_saturated``, ``n_capped``).
    """

    n_in: int
    n_out: int = 1
    capacity: int = 256
    max_reg: int = 0
    diag_only: bool = True
    meta: bool = False
    update_D: bool = True
    kernel: str = "gaussian"
    active_size: int = 64
    prune: str = "narrower"
    metric_optimizer: str = "reference"
    linear_cache: bool = False
    capacity_limit: int | None = None
    reg_limit: int = 0
    active_limit: int | None = None
    search_size: int = 0
    active_block: int = 8

    @property
    def lin_size(self) -> int:
        """Size of ``rf.lin``: N + 1 with ``linear_cache``, else 0."""
        return self.n_in + 1 if self.linear_cache else 0

    @property
    def top_k(self) -> int:
        """The static active-set size actually used: min(active_size, capacity)."""
        return min(self.active_size, self.capacity)

    @property
    def uses_search(self) -> bool:
        """Whether updates find their active set among candidates (`jlwpr._src.search`)."""
        return 0 < self.search_size < self.capacity

    @property
    def max_directions(self) -> int:
        """The PLS depth an RF may reach: min(N, reg_limit) (N if no limit was set)."""
        return min(self.n_in, self.reg_limit) if self.reg_limit else self.n_in

    @property
    def metric_shape(self) -> tuple[int, ...]:
        """Shape of one RF's M, D, alpha: (N,) if diag_only else (N, N)."""
        return (self.n_in,) if self.diag_only else (self.n_in, self.n_in)

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-serialisable dict."""
        return dataclasses.asdict(self)


jax.tree_util.register_static(LWPRConfig)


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

#: optax optimizers (first argument: the learning rate) that may replace the reference's
#: metric rule by name (``metric_optimizer``).
METRIC_OPTIMIZERS = ("reference", "sgd", "adam", "adabelief", "adagrad", "rmsprop", "yogi")


def _is_tracer(x: Any) -> bool:
    return isinstance(x, jax.core.Tracer)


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


def as_input(cfg: LWPRConfig, x: Any, dtype: Any) -> jax.Array:
    """One raw input x as a (n_in,) array of the state's dtype, or ValueError."""
    check_input_array("x", x)
    x = jnp.asarray(x, dtype)
    if x.shape != (cfg.n_in,):
        raise ValueError(f"x must have shape ({cfg.n_in},), got {x.shape}")
    return x


def as_sample(cfg: LWPRConfig, x: Any, y: Any, dtype: Any) -> tuple[jax.Array, jax.Array]:
    """One sample as arrays x (n_in,), y (n_out,) (a scalar y for n_out = 1), or ValueError."""
    x = as_input(cfg, x, dtype)
    check_input_array("y", y)
    y = jnp.asarray(y, dtype)
    if y.ndim == 0 and cfg.n_out == 1:
        y = y[None]
    if y.shape != (cfg.n_out,):
        raise ValueError(f"y must have shape ({cfg.n_out},), got {y.shape}")
    return x, y


def as_stream(cfg: LWPRConfig, X: Any, Y: Any, dtype: Any) -> tuple[jax.Array, jax.Array]:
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
    if _is_tracer(cutoff):
        return
    _scalar("cutoff", cutoff, 0.0, 1.0, False, True)


def _real(name: str, v: Any) -> np.ndarray:
    """``v`` as a float64 array, or ValueError naming ``name`` if it is not real numbers."""
    if isinstance(v, str | bytes):
        raise ValueError(f"{name} must be a number, got the string {v!r}")
    a = np.asarray(v)
    if a.dtype.kind not in "iuf":
        what = "booleans" if a.dtype.kind == "b" else f"dtype {a.dtype}"
        raise ValueError(f"{name} must be a real number or array of them, got {what}: {v!r}")
    return a.astype(np.float64)


def _scalar(name: str, v: Any, lo: float, hi: float, lo_open: bool, hi_open: bool) -> float:
    a = _real(name, v)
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


def _positive_vector(name: str, v: Any, n: int) -> np.ndarray:
    a = _real(name, v)
    if a.ndim == 0:
        a = np.full((n,), float(a))
    if a.shape != (n,):
        raise ValueError(f"{name} must be a scalar or have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"{name} must be finite and > 0, got {a}")
    return a


def metric_from_init_D(init_D: Any, n_in: int, diag_only: bool) -> tuple[np.ndarray, np.ndarray]:
    """Validate ``init_D`` (scalar, (N,) or (N, N) SPD) and return (D, M) metric-shaped (float64).

    Raises:
      ValueError: if D is not finite, not positive / not symmetric positive definite, or (with
        ``diag_only``) not diagonal.
    """
    a = _real("init_D", init_D)
    if a.ndim == 0 or a.ndim == 1:
        d = _positive_vector("init_D", a, n_in)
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
    a = _real("init_alpha", init_alpha)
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
        penalty=_scalar("penalty", h["penalty"], 0.0, math.inf, False, True),
        w_gen=_scalar("w_gen", h["w_gen"], 0.0, 1.0, True, True),
        w_prune=_scalar("w_prune", h["w_prune"], 0.0, 1.0, True, False),
        meta_rate=_scalar("meta_rate", h["meta_rate"], 0.0, math.inf, True, True),
        init_lambda=_scalar("init_lambda", h["init_lambda"], 0.0, 1.0, True, False),
        final_lambda=_scalar("final_lambda", h["final_lambda"], 0.0, 1.0, True, False),
        tau_lambda=_scalar("tau_lambda", h["tau_lambda"], 0.0, 1.0, False, False),
        init_S2=_scalar("init_S2", h["init_S2"], 0.0, math.inf, True, True),
        add_threshold=_scalar("add_threshold", h["add_threshold"], 0.0, math.inf, True, True),
        kappa=_scalar("kappa", h["kappa"], 0.0, math.inf, True, True),
        metric_rate=_scalar("metric_rate", h["metric_rate"], 0.0, math.inf, True, True),
    )
    norm_in = _positive_vector("norm_in", h["norm_in"], n_in)
    norm_out = _positive_vector("norm_out", h["norm_out"], n_out)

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
    if any(_is_tracer(x) for x in leaves):
        return  # traced (e.g. under vmap): values were validated by make_params
    if any(np.ndim(x) > len(want.get(k, ())) for k, x in params._asdict().items()):
        return  # a batch of params (for vmap): validate each by make_params beforehand
    p = {k: np.asarray(v, dtype=np.float64) for k, v in params._asdict().items()}
    p.pop("init_M")
    make_params(cfg.n_in, cfg.n_out, diag_only=cfg.diag_only, **p)


def check_size(name: str, v: Any, lo: int) -> int:
    """``v`` as a size (an integer >= ``lo``, not a bool), or ValueError naming ``name``."""
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < lo:
        raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return int(v)


def check_active_block(v: Any) -> int:
    """``v`` as a valid `LWPRConfig.active_block`: 0, or an integer ≥ 2 (the first block holds
    the two most active RFs)."""
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 0 or v == 1:
        raise ValueError(f"active_block must be 0 or an integer >= 2, got {v!r}")
    return int(v)


def make_config(n_in: int, n_out: int = 1, **fields: Any) -> LWPRConfig:
    """Validate the static switches, shapes and limits (the fields of :class:`LWPRConfig`,
    its defaults where not given) and return the config.

    Raises:
      ValueError: on an unknown field, a non-positive size, ``capacity < 2``, ``max_reg``
        outside [1, n_in], a size above its limit, an unknown kernel, pruning rule or metric
        optimizer.
    """
    names = {f.name for f in dataclasses.fields(LWPRConfig)} - {"n_in", "n_out"}
    unknown = set(fields) - names
    if unknown:
        raise ValueError(f"unknown LWPR option(s): {sorted(unknown)}")

    for name in ("diag_only", "meta", "update_D", "linear_cache"):
        if name in fields and not isinstance(fields[name], bool | np.bool_):
            raise ValueError(f"{name} must be True or False, got {fields[name]!r}")
    c = LWPRConfig(n_in=check_size("n_in", n_in, 1), n_out=check_size("n_out", n_out, 1), **fields)
    n_in = c.n_in
    kernel = str(c.kernel).lower()
    if kernel not in KERNELS:
        raise ValueError(f"kernel must be one of {KERNELS}, got {c.kernel!r}")
    if c.prune not in PRUNE_RULES:
        raise ValueError(f"prune must be one of {PRUNE_RULES}, got {c.prune!r}")
    if c.metric_optimizer not in METRIC_OPTIMIZERS:
        raise ValueError(
            f"metric_optimizer must be one of {METRIC_OPTIMIZERS}, got {c.metric_optimizer!r}"
        )
    max_reg = n_in if fields.get("max_reg") is None else check_size("max_reg", c.max_reg, 1)
    reg_limit = n_in if fields.get("reg_limit") is None else check_size("max_reg", c.reg_limit, 1)
    for v in (max_reg, reg_limit):
        if v > n_in:
            raise ValueError(f"max_reg must be <= n_in = {n_in}, got {v}")
    c = dataclasses.replace(
        c,
        kernel=kernel,
        capacity=check_size("capacity", c.capacity, 2),
        max_reg=max_reg,
        reg_limit=reg_limit,
        active_size=check_size("active_size", c.active_size, 2),
        capacity_limit=None if c.capacity_limit is None
        else check_size("capacity_limit", c.capacity_limit, 2),
        active_limit=None if c.active_limit is None else check_size("active_limit", c.active_limit, 2),
        search_size=check_size("search_size", c.search_size, 0),
        active_block=check_active_block(c.active_block),
        diag_only=bool(c.diag_only),
        meta=bool(c.meta),
        update_D=bool(c.update_D),
        linear_cache=bool(c.linear_cache),
    )
    for name, size, lim in (("capacity", c.capacity, c.capacity_limit),
                            ("max_reg", c.max_reg, c.reg_limit),
                            ("active_size", c.active_size, c.active_limit)):
        if lim is not None and size > lim:
            raise ValueError(f"{name} = {size} exceeds its limit {lim}")
    if 0 < c.search_size < min(c.active_size, c.capacity):
        raise ValueError(f"search_size = {c.search_size} must be 0 or at least the active set")
    return c
