"""The static configuration of an LWPR model: its switches, allocated sizes and their ceilings
(docs/algorithm.md §8, ``docs/growth.md``)."""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import numpy as np

from .checks import check_size

KERNELS = ("gaussian", "bisquare")
PRUNE_RULES = ("narrower", "wider")

#: optax optimizers (first argument: the learning rate) that may replace the reference's
#: metric rule by name (``metric_optimizer``).
METRIC_OPTIMIZERS = ("reference", "sgd", "adam", "adabelief", "adagrad", "rmsprop", "yogi")



@dataclasses.dataclass(frozen=True)
class LWPRConfig:
    """Static shapes and switches of an LWPR model (hashable; a static pytree node).

    Changing any field recompiles; numeric hyperparameters live in :class:`LWPRParams`.

    Attributes:
      n_in: input dimension N.
      n_out: number of outputs (one independent RF set per output, docs/algorithm.md §1).
      capacity: K, the RF slots per output allocated now (at most ``capacity_limit``).
      max_reg: R, the PLS directions per RF allocated now (at most ``reg_limit``).
      diag_only: diagonal distance metric (D, M, alpha stored as (N,) vectors, O(N) kernels).
      meta: IDBD meta-learning of the metric learning rates (docs/algorithm.md §3.2c).
      update_D: adapt the distance metric at all.
      kernel: ``"gaussian"`` or ``"bisquare"`` (docs/algorithm.md §3.1).
      active_size: A, the active set allocated now (the top-k of the activations an update
        or a prediction visits; RFs beyond the ``active_size`` most active ones are ignored;
        at most ``active_limit``).
      prune: ``"narrower"`` (doc/Matlab rule, default) or ``"wider"`` (the C library's rule).
      metric_optimizer: ``"reference"`` (the reference's rule, default) or the name of an
        optax optimizer in `METRIC_OPTIMIZERS`, run at the rate ``metric_rate`` of
        :class:`LWPRParams` after the transient scaling (docs/algorithm.md §3.2c; `jlwpr._src.metric`). A
        name, not a callable: it hashes by value and a saved model records it.
      linear_cache: keep each RF's prediction as a linear model (``rf.lin``), so that a
        prediction without confidence is one pass over all slots. It pays where every step
        predicts over all RFs (cutoff 0, the closed loop) and costs the updates a little.
      capacity_limit: the most RF slots per output the model may grow to (None: no limit).
      reg_limit: R_max, the most PLS directions an RF may have (≤ N; the reference's R_max = N).
      active_limit: the largest active set the model may grow to (None: the capacity).
      search_size: candidates per output of the update's search for its active set (0: every
        update reads all slots; ``jlwpr._src.search``). The search is used where the capacity
        exceeds it.
      active_block: rows per block of the update's active set (0: the whole active set in
        one vectorised update). The first block of each output is always updated; the RFs
        with w > 0.001 beyond it are updated in blocks of this many rows, as many as the
        sample needs (a loop whose trip count follows the data; inside ``vmap`` it runs the
        batch's largest count and selects the store at every trip, so set 0 there).
      live_prefix: the passes over all slots (the distances of `store.store_distances`, the
        prediction's sums of `predict.slot_sums`) read only the leading slots of each output
        that hold every live RF, rounded up to a size of `store.prefix_sizes`, so that their
        cost follows the live RFs, not the allocation (a ``lax.switch`` on that size; inside
        ``vmap`` every branch of it runs, so set False there; the result is the same).

    ``capacity``, ``max_reg`` and ``active_size`` are always the allocated shapes and the
    three ``*_limit`` fields always the ceilings they may grow to (the names `jlwpr.init`
    takes for each, too) between compiled chunks (`jlwpr.growth.resize`,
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
    live_prefix: bool = True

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

    for name in ("diag_only", "meta", "update_D", "linear_cache", "live_prefix"):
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
    reg_limit = n_in if fields.get("reg_limit") is None else check_size("reg_limit", c.reg_limit, 1)
    for name, v in (("max_reg", max_reg), ("reg_limit", reg_limit)):
        if v > n_in:
            raise ValueError(f"{name} must be <= n_in = {n_in}, got {v}")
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
        live_prefix=bool(c.live_prefix),
    )
    for name, size, lim in (("capacity", c.capacity, c.capacity_limit),
                            ("max_reg", c.max_reg, c.reg_limit),
                            ("active_size", c.active_size, c.active_limit)):
        if lim is not None and size > lim:
            raise ValueError(f"{name} = {size} exceeds its limit {lim}")
    if 0 < c.search_size < min(c.active_size, c.capacity):
        raise ValueError(f"search_size = {c.search_size} must be 0 or at least the active set")
    return c
