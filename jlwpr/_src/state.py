"""A whole model: the packed RFs, hyperparameters, counters, the search cache and the static
config; `init` (docs/algorithm.md §1, §2, §8; ``docs/growth.md``)."""

from __future__ import annotations

import dataclasses
import os
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from .checks import check_dtype, check_size
from .config import LWPRConfig, make_config
from .params import DEFAULTS, LWPRParams, check_params, make_params
from .rf import RFState, with_linear_models
from .store import RFStore, empty_store, layout, slot_bytes

BLOCK = 32  #: slots per box of the search's index (`jlwpr._src.search`).


class Search(NamedTuple):
    """The search's box index (`jlwpr._src.search`): per output and block of `BLOCK` slots,
    the box of the live centres and the least per-coordinate metric weights; it follows the
    store while ``valid``."""

    lo: jax.Array  #: (n_out, blocks, N) least centre coordinate of each block (+inf: empty).
    hi: jax.Array  #: (n_out, blocks, N) greatest centre coordinate (-inf: empty).
    g: jax.Array  #: (n_out, blocks, N) least metric weight (`search.bound_weights`; +inf: empty).
    valid: jax.Array  #: () bool, the boxes follow the store.
    n_refresh: jax.Array  #: () int32, builds of the boxes (passes over all slots) so far.
    n_full: jax.Array  #: () int32, steps that read all slots (too many blocks near x̂).


def empty_search(cfg: LWPRConfig, dtype: Any) -> Search:
    """A box index to be built at its first use (no blocks while the search is off)."""
    zi = jnp.zeros((), jnp.int32)
    nb = -(-cfg.capacity // BLOCK) if cfg.uses_search else 0
    box = jnp.zeros((cfg.n_out, nb, cfg.n_in), dtype)
    return Search(lo=box, hi=box, g=box, valid=jnp.zeros((), bool), n_refresh=zi, n_full=zi)


class LWPRState(NamedTuple):
    """A whole LWPR model: RFs, hyperparameters, counters and the static config.

    The RFs are stored packed in an :class:`RFStore` (one row per slot and block), so that the
    active set is one gather and one scatter per block; ``state.rfs`` unpacks them into an
    :class:`RFState` with leading axes (n_out, K_max) and ``state.with_rfs(rfs)`` packs an
    edited one back. ``config`` is a static pytree node (no leaves), so ``jit`` caches on it and
    ``vmap`` over a state with batched ``params`` needs a single compilation.
    """

    store: RFStore  #: packed RFs, leading axis n_out·K_max (output-major).
    params: LWPRParams  #: numeric hyperparameters (array leaves).
    n_data: jax.Array  #: () int32, accepted samples.
    #: () int32, samples skipped because x or y was not finite or, normalised, beyond
    #: `checks.sample_bound` (its squares would overflow the dtype).
    n_skipped: jax.Array
    n_refused: jax.Array  #: (n_out,) int32, RFs refused because the capacity was full (at its
    #: limit; a non-finite RF is counted in ``n_rejected``).
    n_pruned: jax.Array  #: (n_out,) int32, pruned RFs.
    n_saturated: jax.Array  #: (n_out,) int32, updates whose active set was full (see deviations).
    n_capped: jax.Array  #: (n_out,) int32, updates in which an RF needed a PLS direction
    #: beyond ``max_reg``.
    #: (n_out,) int32, what was not finite and so not kept: new RFs whose model was not
    #: finite, RF updates that overflowed (the RF keeps its state before the
    #: sample), and samples whose residual-mode prior value was not finite in that output.
    n_rejected: jax.Array
    search: Search  #: the box index of the update's search for its active set.
    config: LWPRConfig  #: static shapes and switches.

    @property
    def rfs(self) -> RFState:
        """The RFs as an :class:`RFState` with leading axes (..., n_out, K_max)."""
        c = self.config
        st = self.store
        shape = st.f.shape[:-2] + (c.n_out, c.capacity)
        return layout(c).unpack(
            jax.tree_util.tree_map(lambda a: a.reshape(shape + a.shape[-1:]), st)
        )

    def with_rfs(self, rfs: RFState) -> LWPRState:
        """A copy of the state holding ``rfs`` (an edited ``state.rfs``; the derived ``lin`` is
        recomputed)."""
        rfs = with_linear_models(self.config, rfs)
        st = layout(self.config).pack(rfs, self.store.f.dtype)
        return self._replace(
            store=jax.tree_util.tree_map(
                lambda a: a.reshape(a.shape[:-3] + (a.shape[-3] * a.shape[-2], a.shape[-1])), st
            ),
            search=self.search._replace(valid=jnp.zeros_like(self.search.valid)),
        )


INITIAL_CAPACITY = 64  #: RF slots per output allocated by `init` (below a smaller limit).


INITIAL_ACTIVE = 8  #: active-set size allocated by `init`.


INITIAL_SEARCH = 4 * BLOCK  #: candidates per output of the update's search (`jlwpr._src.search`).


def init(
    n_in: int,
    n_out: int = 1,
    *,
    capacity_limit: int | None = None,
    reg_limit: int | None = None,
    active_limit: int | None = None,
    capacity: int | None = None,
    max_reg: int | None = None,
    active_size: int | None = None,
    params: LWPRParams | None = None,
    dtype: Any = None,
    **options: Any,
) -> LWPRState:
    """Create an empty LWPR model (docs/algorithm.md §2 defaults, §8 layout; ``docs/growth.md``).

    Each size has two names, as in :class:`LWPRConfig`: a ceiling (``*_limit``), the most it
    may grow to, and an allocation, what the arrays hold now. The model starts with
    ``INITIAL_CAPACITY`` slots per output, an active set of ``INITIAL_ACTIVE`` and two PLS
    directions per RF (each within its ceiling) unless the allocations are given, and `fit`
    (and the prior learner's and the closed loop's chunked runs) grow them between compiled
    chunks, exactly: a run that grows equals a run that started at its ceilings.

    Args:
      n_in: input dimension N.
      n_out: number of outputs.
      capacity_limit: the most RF slots per output (None: no limit); RFs beyond it are refused
        and counted in ``n_refused``.
      reg_limit: R_max, the most PLS directions per RF (None: N, as the reference); a
        direction beyond it is withheld and counted in ``n_capped``.
      active_limit: the largest active set an update visits (None: the capacity); a surplus
        of RFs with w > 0.001 is counted in ``n_saturated``.
      capacity: the RF slots per output allocated at the start (None: ``INITIAL_CAPACITY``,
        or the ceiling if smaller).
      max_reg: the PLS directions per RF allocated at the start (None: 2, or the ceiling).
      active_size: the active set allocated at the start (None: ``INITIAL_ACTIVE``, or the
        capacity or the ceiling if smaller).
      params: ready-made :class:`LWPRParams` (e.g. traced under ``vmap``); exclusive with the
        hyperparameter keywords.
      dtype: float dtype of the state (default JAX's default float; float64 needs x64).
      **options: the switches of :class:`LWPRConfig` (``diag_only``, ``meta``, ``update_D``,
        ``kernel``, ``prune``, ``metric_optimizer``, ``linear_cache``, ``active_block``,
        ``live_prefix``) and
        the hyperparameters of :func:`make_params` by their reference names (``init_D``,
        ``w_gen``, ...).

    Returns:
      An :class:`LWPRState` with no RFs.

    Raises:
      ValueError: on invalid shapes, switches or hyperparameter values, or an allocation
        above its ceiling (before any tracing).
    """
    hyper = {k: v for k, v in options.items() if k in DEFAULTS}
    switches = {k: v for k, v in options.items() if k not in DEFAULTS}
    for name, v in (("capacity_limit", capacity_limit), ("reg_limit", reg_limit),
                    ("active_limit", active_limit), ("capacity", capacity),
                    ("max_reg", max_reg), ("active_size", active_size)):
        if v is not None:
            check_size(name, v, 1 if name in ("reg_limit", "max_reg") else 2)
    limits = make_config(n_in, n_out, capacity_limit=capacity_limit, reg_limit=reg_limit,
                         active_limit=active_limit, capacity=2, max_reg=1, active_size=2,
                         **switches)
    K = capacity or min(INITIAL_CAPACITY, limits.capacity_limit or INITIAL_CAPACITY)
    A = active_size or min(INITIAL_ACTIVE, K, limits.active_limit or K)
    cfg = make_config(**{
        **limits.to_dict(),
        "capacity": K,
        "max_reg": max_reg or min(2, limits.max_directions),
        "active_size": A,
        "search_size": max(INITIAL_SEARCH, A),
    })
    diag_only = cfg.diag_only
    if params is None:
        params = make_params(n_in, n_out, diag_only=diag_only, dtype=dtype, **hyper)
    else:
        if hyper:
            raise ValueError("pass either params= or hyperparameter keywords, not both")
        check_params(params, cfg)
        if dtype is not None:
            dt = check_dtype(dtype)
            params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dt), params)
    dt = jnp.result_type(params.w_gen)
    _check_store_fits(limits, dt.itemsize)
    zi = jnp.zeros((), jnp.int32)
    zo = jnp.zeros((n_out,), jnp.int32)
    return LWPRState(
        store=empty_store(cfg, params, dt),
        params=params,
        n_data=zi,
        n_skipped=zi,
        n_refused=zo,
        n_pruned=zo,
        n_saturated=zo,
        n_capped=zo,
        n_rejected=zo,
        search=empty_search(cfg, dt),
        config=cfg,
    )


def _check_store_fits(limits: LWPRConfig, itemsize: int) -> None:
    """Refuse a capacity ceiling whose store could not be allocated: beyond the int32 slot
    indices, or larger than this machine's memory at the ceilings (`jlwpr.growth.at_limits`, which a
    traced run allocates)."""
    K = limits.capacity_limit
    if K is None:
        return
    slots = limits.n_out * K
    if slots >= 2**31:
        raise ValueError(f"capacity_limit = {K} gives n_out × capacity_limit = {slots} RF slots, "
                         "beyond the int32 slot indices (2**31)")
    need = slots * slot_bytes(dataclasses.replace(limits, max_reg=limits.max_directions),
                              itemsize)
    have = _memory_bytes()
    if have and need > have:
        raise ValueError(
            f"capacity_limit = {K} would need {need / 1e9:.3g} GB for the store at its ceiling "
            f"({limits.n_out} output(s) × {K} slots × {need // slots} bytes), more than this "
            f"machine's memory ({have / 1e9:.3g} GB); give a smaller capacity_limit, or None to "
            "grow without a ceiling")


def _memory_bytes() -> int:
    """This machine's physical memory in bytes (0 where the OS does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return 0


def num_rfs(state: LWPRState) -> jax.Array:
    """Number of live RFs per output, shape (..., n_out)."""
    return jnp.sum(state.rfs.active, axis=-1).astype(jnp.int32)
