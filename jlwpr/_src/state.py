"""Model state: stacked receptive fields in packed slots with masks, sized by the config
(spec §1, §8; ``docs/growth.md``)."""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import kernels
from . import metric as metric_lib
from .params import LWPRConfig, LWPRParams, check_params, make_config, make_params


class RFState(NamedTuple):
    """Receptive fields of all outputs, stacked with leading axes (n_out, K_max).

    Per-RF shapes below omit the leading (n_out, K_max); N = n_in, R = max_reg; "metric" is (N,)
    for a diagonal metric and (N, N) (upper-triangular M) for a full one. PLS arrays are stored
    direction-major: row j of U is u_j.
    """

    active: jax.Array  #: () bool, slot holds a live RF.
    n_reg: jax.Array  #: () int32, number of live PLS directions R.
    trustworthy: jax.Array  #: () bool, sticky flag n_data₁ > 2N (or seeded by a given model).
    seeded: jax.Array  #: () bool, created from a given linear model (spec §9).
    c: jax.Array  #: (N,) centre.
    M: jax.Array  #: metric, Cholesky factor of D.
    D: jax.Array  #: metric, distance metric D = MᵀM.
    lin: jax.Array  #: (N+1,) cached linear model (a, b): ŷ(x̂) = a + bᵀ(x̂ − c) (derived, §4);
    #: (0,) without ``linear_cache``.
    opt: Any  #: metric optimizer state (reference: (EmptyState, LWPRRateState(alpha, b, h))).
    mean_x: jax.Array  #: (N,) weighted input mean.
    var_x: jax.Array  #: (N,) weighted input variance.
    beta0: jax.Array  #: () local intercept (weighted mean of ŷ).
    U: jax.Array  #: (R, N) PLS regression directions.
    P: jax.Array  #: (R, N) PLS input loadings.
    beta: jax.Array  #: (R,) PLS coefficients.
    SXresYres: jax.Array  #: (R, N) sufficient statistics of U.
    SSXres: jax.Array  #: (R, N) sufficient statistics of P.
    SSs2: jax.Array  #: (R,) Σ w s².
    SSYres: jax.Array  #: (R,) Σ w s t.
    sum_w: jax.Array  #: (R,) accumulated activation per direction.
    n_data: jax.Array  #: (R,) effective data count per direction.
    lam: jax.Array  #: (R,) forgetting factor per direction.
    sum_e_cv2: jax.Array  #: (R,) accumulated CV error per PLS stage.
    sum_e2: jax.Array  #: () accumulated non-CV error.
    SSp: jax.Array  #: () statistic of the confidence bounds.
    H: jax.Array  #: (R,) memory terms of the metric gradient.
    r: jax.Array  #: (R,) memory terms of the metric gradient.


class RFStore(NamedTuple):
    """Packed RF slots: one row per slot in each block, leading axis n_out·K_max (output-major).

    ``c``, ``D`` and ``lin`` are kept contiguous (a prediction over all slots reads only them);
    every other float field is packed into ``f`` and every int/bool field into ``i``.
    """

    f: jax.Array  #: (n_out·K_max, F) packed float fields.
    i: jax.Array  #: (n_out·K_max, F_i) packed int32 fields (bools as 0/1).
    c: jax.Array  #: (n_out·K_max, N) centres.
    D: jax.Array  #: (n_out·K_max, N) or (n_out·K_max, N·N) distance metrics.
    lin: jax.Array  #: (n_out·K_max, N+1) cached linear models (a, b); width 0 if not cached.


class Field(NamedTuple):
    """Where one RF leaf lives in the packed rows."""

    block: str  #: "f", "i", "c", "D" or "lin".
    offset: int
    shape: tuple[int, ...]
    dtype: str  #: original dtype name ("bool", "int32", ... or "float").


@dataclasses.dataclass(frozen=True)
class Layout:
    """Static packing of one RF into the rows of an :class:`RFStore`."""

    treedef: Any
    fields: tuple[Field, ...]

    def unpack(self, store: RFStore) -> RFState:
        """RFState with the leading axes of the store's rows (views; free inside a fusion)."""
        lead = store.f.shape[:-1]
        out = []
        for f in self.fields:
            size = math.prod(f.shape)
            src = getattr(store, f.block)
            a = src[..., f.offset : f.offset + size].reshape(lead + f.shape)
            if f.dtype == "bool":
                a = a != 0
            elif f.block == "i":
                a = a.astype(f.dtype)
            out.append(a)
        return jax.tree_util.tree_unflatten(self.treedef, out)

    def pack(self, rfs: RFState, dtype: Any) -> RFStore:
        """Inverse of :meth:`unpack`, with the leading axes of ``rfs.c``."""
        leaves = jax.tree_util.tree_leaves(rfs)
        lead = jnp.shape(rfs.c)[:-1]
        parts: dict[str, list[jax.Array]] = {b: [] for b in RFStore._fields}
        for f, a in zip(self.fields, leaves, strict=True):
            a = jnp.broadcast_to(a, lead + f.shape).reshape(lead + (math.prod(f.shape),))
            parts[f.block].append(a.astype(jnp.int32 if f.block == "i" else dtype))
        return RFStore(**{k: jnp.concatenate(v, -1) for k, v in parts.items()})


@functools.cache
def layout(cfg: LWPRConfig) -> Layout:
    """The packing of an RF for ``cfg`` (shapes only; cached per config)."""
    params = make_params(cfg.n_in, cfg.n_out, diag_only=cfg.diag_only, dtype=jnp.float32)
    one = jax.eval_shape(lambda: _single_empty_rf(cfg, params, jnp.float32))
    leaves, treedef = jax.tree_util.tree_flatten(one)
    names = RFState._fields
    fields, off = [], {b: 0 for b in RFStore._fields}
    for k, a in enumerate(leaves):
        size = math.prod(a.shape)
        name = names[k] if k < names.index("opt") else None
        if name in ("c", "D", "lin"):
            block, dt = name, "float"
        elif jnp.issubdtype(a.dtype, jnp.floating):
            block, dt = "f", "float"
        else:
            block, dt = "i", str(a.dtype)
        fields.append(Field(block, off[block], tuple(a.shape), dt))
        off[block] += size
    return Layout(treedef=treedef, fields=tuple(fields))


@functools.cache
def fields(cfg: LWPRConfig) -> RFState:
    """The :class:`Field` of every RF leaf, as an :class:`RFState` of fields (static)."""
    lay = layout(cfg)
    return jax.tree_util.tree_unflatten(lay.treedef, lay.fields)


def store_distances(cfg: LWPRConfig, store: Any, x: jax.Array) -> jax.Array:
    """Distances q of all slots at the normalised input x̂, (n_out, K_max); +inf where empty.

    One pass over the centre and metric blocks of the packed store (`kernels.distances`).
    """
    O, K = cfg.n_out, cfg.capacity
    active = store.i[:, fields(cfg).active.offset].reshape(O, K) != 0
    D = store.D.reshape((O, K) + cfg.metric_shape)
    return jax.vmap(lambda c, D, a: kernels.distances(c, D, a, x, cfg.diag_only))(
        store.c.reshape(O, K, cfg.n_in), D, active
    )


def take_rows(store: Any, idx: jax.Array) -> Any:
    """Rows ``idx`` (in bounds) of every block of a store (fast gathers on CPU)."""
    return jax.tree_util.tree_map(
        lambda a: a.at[idx].get(mode="promise_in_bounds", unique_indices=True), store
    )


def put_rows(store: Any, idx: jax.Array, rows: Any, *, drop: bool = False) -> Any:
    """Write rows at unique indices ``idx`` (in-place scatters); with ``drop`` out-of-bounds
    indices are ignored."""
    mode = "drop" if drop else "promise_in_bounds"
    return jax.tree_util.tree_map(
        lambda a, b: a.at[idx].set(b, mode=mode, unique_indices=True), store, rows
    )


class Search(NamedTuple):
    """Candidate slots of the last refresh (`jlwpr._src.search`): exact within ``rho`` of
    ``x_ref`` while ``valid``."""

    idx: jax.Array  #: (n_out, C) int32 candidate slots of each output (-1: none).
    x_ref: jax.Array  #: (N,) normalised input of the last refresh.
    rho: jax.Array  #: () radius (Euclidean, normalised input) of exactness.
    valid: jax.Array  #: () bool, the candidates follow the store.
    n_refresh: jax.Array  #: () int32, refreshes (passes over all slots) so far.
    n_full: jax.Array  #: () int32, steps that read all slots (too many RFs near x̂).


def empty_search(cfg: LWPRConfig, dtype: Any) -> Search:
    """A search cache to be refreshed at its first use."""
    zi = jnp.zeros((), jnp.int32)
    return Search(idx=jnp.full((cfg.n_out, cfg.search_size), -1, jnp.int32),
                  x_ref=jnp.zeros((cfg.n_in,), dtype), rho=jnp.zeros((), dtype),
                  valid=jnp.zeros((), bool), n_refresh=zi, n_full=zi)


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
    n_skipped: jax.Array  #: () int32, samples skipped because x or y was not finite.
    n_refused: jax.Array  #: (n_out,) int32, RFs refused because the capacity was full (at its
    #: limit; a non-finite RF is counted in ``n_rejected``).
    n_pruned: jax.Array  #: (n_out,) int32, pruned RFs.
    n_saturated: jax.Array  #: (n_out,) int32, updates whose active set was full (see deviations).
    n_capped: jax.Array  #: (n_out,) int32, updates in which an RF needed a PLS direction
    #: beyond ``max_reg``.
    n_rejected: jax.Array  #: (n_out,) int32, new RFs rejected because their model was not finite.
    search: Search  #: candidate slots of the update's active-set search.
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
        from .regression import with_linear_models  # regression imports this module

        rfs = with_linear_models(self.config, rfs)
        st = layout(self.config).pack(rfs, self.store.f.dtype)
        return self._replace(
            store=jax.tree_util.tree_map(
                lambda a: a.reshape(a.shape[:-3] + (a.shape[-3] * a.shape[-2], a.shape[-1])), st
            ),
            search=self.search._replace(valid=jnp.zeros_like(self.search.valid)),
        )


def _single_empty_rf(cfg: LWPRConfig, params: LWPRParams, dtype: Any) -> RFState:
    """One empty (inactive) RF slot, no leading axes."""
    N, R = cfg.n_in, cfg.max_reg
    ms = cfg.metric_shape
    tx = metric_lib.metric_optimizer_for(cfg, params)
    z = functools.partial(jnp.zeros, dtype=dtype)
    return RFState(
        active=jnp.zeros((), bool),
        n_reg=jnp.zeros((), jnp.int32),
        trustworthy=jnp.zeros((), bool),
        seeded=jnp.zeros((), bool),
        c=z((N,)),
        M=z(ms),
        D=z(ms),
        lin=z((cfg.lin_size,)),
        opt=tx.init(z(ms)),
        mean_x=z((N,)),
        var_x=z((N,)),
        beta0=z(()),
        U=z((R, N)),
        P=z((R, N)),
        beta=z((R,)),
        SXresYres=z((R, N)),
        SSXres=z((R, N)),
        SSs2=z((R,)),
        SSYres=z((R,)),
        sum_w=z((R,)),
        n_data=z((R,)),
        lam=z((R,)),
        sum_e_cv2=z((R,)),
        sum_e2=z(()),
        SSp=z(()),
        H=z((R,)),
        r=z((R,)),
    )


def empty_store(cfg: LWPRConfig, params: LWPRParams, dtype: Any) -> RFStore:
    """Packed all-empty RF slots, leading axis n_out·K_max."""
    one = layout(cfg).pack(_single_empty_rf(cfg, params, dtype), dtype)
    n = cfg.n_out * cfg.capacity
    return jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(a, (n,) + a.shape[-1:]) + jnp.zeros((), a.dtype), one
    )


INITIAL_CAPACITY = 64  #: RF slots per output allocated by `init` (below a smaller limit).
INITIAL_ACTIVE = 8  #: active-set size allocated by `init`.
INITIAL_SEARCH = 32  #: candidates per output of the update's search (`jlwpr._src.search`).


def init(
    n_in: int,
    n_out: int = 1,
    *,
    capacity: int | None = None,
    max_reg: int | None = None,
    diag_only: bool = True,
    meta: bool = False,
    update_D: bool = True,
    kernel: str = "gaussian",
    active_size: int | None = None,
    prune: str = "narrower",
    metric_optimizer: str = "reference",
    linear_cache: bool = False,
    params: LWPRParams | None = None,
    dtype: Any = None,
    **hyper: Any,
) -> LWPRState:
    """Create an empty LWPR model (spec §2 defaults; spec §8 layout; ``docs/growth.md``).

    The sizes are ceilings, not allocations: the model starts with ``INITIAL_CAPACITY`` slots
    per output, an active set of ``INITIAL_ACTIVE`` and two PLS directions per RF, and `fit`
    (and the prior learner's and the closed loop's chunked runs) grow them between compiled
    chunks, exactly: a run that grows equals a run that started at its limits.

    Args:
      n_in: input dimension N.
      n_out: number of outputs.
      capacity: the most RF slots per output (None: no limit); RFs beyond it are refused and
        counted in ``n_refused``.
      max_reg: R_max PLS directions per RF (default N, as the reference); a direction beyond
        it is withheld and counted in ``n_capped``.
      diag_only, meta, update_D, kernel: the reference's switches (spec §2).
      active_size: the largest active set an update visits (None: the capacity); a surplus of
        RFs with w > 0.001 is counted in ``n_saturated``.
      prune: ``"narrower"`` (default; doc/Matlab) or ``"wider"`` (C library).
      metric_optimizer: ``"reference"`` (the reference's rule) or an optax optimizer's name
        (``"adam"``, ...; `METRIC_OPTIMIZERS`) run at the rate ``metric_rate``.
      linear_cache: keep each RF's prediction as a linear model (``rf.lin``): predictions
        without confidence become one pass over all slots, updates a little dearer.
      params: ready-made :class:`LWPRParams` (e.g. traced under ``vmap``); exclusive with
        ``**hyper``.
      dtype: float dtype of the state (default JAX's default float; float64 needs x64).
      **hyper: hyperparameters of spec §2 by their reference names (``init_D``, ``init_alpha``,
        ``w_gen``, ``w_prune``, ``penalty``, ``meta_rate``, ``init_lambda``, ``final_lambda``,
        ``tau_lambda``, ``init_S2``, ``add_threshold``, ``norm_in``, ``norm_out``), ``kappa`` and
        ``metric_rate``.

    Returns:
      An :class:`LWPRState` with no RFs.

    Raises:
      ValueError: on invalid shapes, switches or hyperparameter values (before any tracing).
    """
    cfg = make_config(
        n_in,
        n_out,
        capacity=2,
        max_reg=1,
        diag_only=diag_only,
        meta=meta,
        update_D=update_D,
        kernel=kernel,
        active_size=2,
        prune=prune,
        metric_optimizer=metric_optimizer,
        linear_cache=linear_cache,
        capacity_limit=capacity,
        reg_limit=max_reg,
        active_limit=active_size,
    )
    K = min(INITIAL_CAPACITY, cfg.capacity_limit or INITIAL_CAPACITY)
    cfg = dataclasses.replace(
        cfg,
        capacity=K,
        max_reg=min(2, cfg.max_directions),
        active_size=min(INITIAL_ACTIVE, K, cfg.active_limit or K),
        search_size=INITIAL_SEARCH,
    )
    if params is None:
        params = make_params(n_in, n_out, diag_only=diag_only, dtype=dtype, **hyper)
    else:
        if hyper:
            raise ValueError("pass either params= or hyperparameter keywords, not both")
        check_params(params, cfg)
        if dtype is not None:
            params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), params)
    dt = jnp.result_type(params.w_gen)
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


def num_rfs(state: LWPRState) -> jax.Array:
    """Number of live RFs per output, shape (..., n_out)."""
    return jnp.sum(state.rfs.active, axis=-1).astype(jnp.int32)
