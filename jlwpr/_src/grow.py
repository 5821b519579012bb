"""Sizes that follow the live model: resizing a state and running chunks that grow it.

A model's arrays have three sizes (``LWPRConfig``): K RF slots per output (``capacity``), R PLS
directions per RF (``max_reg``) and A active slots per update (``active_size``), each with a
ceiling (``capacity_limit``, ``reg_limit``, ``active_limit``). A compiled chunk runs at fixed
sizes; when it needed more than a size below its ceiling (an RF refused, an active set
saturated, a PLS direction withheld: the counters rose), the chunk is run again from its start
on a state resized to the next size. Resizing only appends empty slots and zero directions,
which every computation ignores (masked sums, first-free slots, the top-k by index), so a run
that grows computes what a run started at the ceilings computes (``docs/growth.md``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .config import check_active_block
from .state import LWPRState, empty_search
from .store import fields, layout

FILL = 0.75  #: a chunk rerun for room gets a capacity its RFs fill at most this much.
#: after a chunk, the capacity grows where the next chunk, gaining MARGIN times as many
#: RFs as this one, would not fit.
MARGIN = 1
DEFAULT_CHUNK = 1024  #: samples per compiled chunk of `fit`.
#: the search's candidates double where more than 1/FULL_SHARE of a chunk's steps read all
#: slots (such a step pays for the box test and the pass over all slots).
FULL_SHARE = 8
_R_FIELDS = ("U", "P", "SXresYres", "SSXres", "beta", "SSs2", "SSYres", "sum_w", "n_data",
             "lam", "sum_e_cv2", "H", "r")  #: RF fields with a leading PLS-direction axis.
_COUNTERS = ("n_refused", "n_saturated", "n_capped")


def _ceilings(cfg) -> tuple[float, int, float]:
    K = cfg.capacity_limit or math.inf
    return K, cfg.max_directions, min(cfg.active_limit or math.inf, K)


def resize(
    state: LWPRState,
    *,
    capacity: int | None = None,
    max_reg: int | None = None,
    active_size: int | None = None,
    search_size: int | None = None,
    active_block: int | None = None,
    live_prefix: bool | None = None,
) -> LWPRState:
    """The same model with larger arrays (any leading batch axes; no computation changes).

    New slots are empty and new PLS directions zero, as in a model that was created with these
    sizes. Sizes only grow, up to the config's limits. ``search_size`` sets the candidates per
    output of the search for the active set (0: every step reads all slots; the result is the
    same, only the cost differs). Switch it off for a ``vmap`` ped run: there both branches of
    its choice between the candidates and all slots run at every step. ``active_block`` sets
    the rows per block of the update's active set (`LWPRConfig`; 0: one vectorised update of
    the whole set, for ``vmap``; the result is the same). ``live_prefix`` switches the passes
    over the live prefix of the slots (`LWPRConfig`; False for ``vmap``; the same result).

    Raises:
      ValueError: if a size shrinks or exceeds its limit.
    """
    cfg = state.config
    new = dict(capacity=capacity or cfg.capacity, max_reg=max_reg or cfg.max_reg,
               active_size=active_size or cfg.active_size)
    for name, lim in zip(new, _ceilings(cfg), strict=True):
        old = getattr(cfg, name)
        if not old <= new[name] <= lim:
            raise ValueError(f"{name} can grow from {old} up to {lim}, got {new[name]}")
    if search_size is not None:
        if isinstance(search_size, bool) or not isinstance(search_size, int) or search_size < 0:
            raise ValueError(f"search_size must be an integer >= 0, got {search_size!r}")
        new["search_size"] = search_size and max(search_size, new["active_size"])
    elif cfg.search_size:
        new["search_size"] = max(cfg.search_size, new["active_size"])
    if active_block is not None:
        new["active_block"] = check_active_block(active_block)
    if live_prefix is not None:
        if not isinstance(live_prefix, bool):
            raise ValueError(f"live_prefix must be True or False, got {live_prefix!r}")
        new["live_prefix"] = live_prefix
    ncfg = dataclasses.replace(cfg, **new)
    store = state.store
    if ncfg.max_reg != cfg.max_reg:
        rfs = state.rfs
        pad = ncfg.max_reg - cfg.max_reg
        lead = rfs.c.ndim - 1

        def grow_r(name: str, a: jax.Array) -> jax.Array:
            if name not in _R_FIELDS:
                return a
            widths = [(0, 0)] * a.ndim
            widths[lead] = (0, pad)
            return jnp.pad(a, widths)

        rfs = rfs._replace(**{k: grow_r(k, v) for k, v in rfs._asdict().items()})
        packed = layout(ncfg).pack(rfs, store.f.dtype)
        store = jax.tree_util.tree_map(
            lambda a: a.reshape(a.shape[:-3] + (a.shape[-3] * a.shape[-2], a.shape[-1])), packed
        )
    if ncfg.capacity != cfg.capacity:
        O, pad = cfg.n_out, ncfg.capacity - cfg.capacity

        def grow_k(a: jax.Array) -> jax.Array:
            a = a.reshape(a.shape[:-2] + (O, cfg.capacity, a.shape[-1]))
            widths = [(0, 0)] * a.ndim
            widths[-2] = (0, pad)
            a = jnp.pad(a, widths)
            return a.reshape(a.shape[:-3] + (O * ncfg.capacity, a.shape[-1]))

        store = jax.tree_util.tree_map(grow_k, store)
    state = state._replace(
        store=store, config=dataclasses.replace(ncfg, search_size=cfg.search_size)
    )
    # the box index has a row per block: it starts afresh at a new size
    if ncfg.search_size == cfg.search_size and ncfg.capacity == cfg.capacity:
        return state
    return _with_search_size(state, ncfg.search_size)


def at_limits(state: LWPRState) -> LWPRState:
    """``state`` resized to its ceilings (the capacity only where it has one): what a run inside
    ``jit`` or ``vmap`` uses, since a traced run cannot grow."""
    K, R, A = _ceilings(state.config)
    cfg = state.config
    K = cfg.capacity if K == math.inf else int(K)
    A = min(A, K)
    return resize(state, capacity=K, max_reg=R, active_size=int(A))


def at_ceilings(cfg) -> bool:
    """Whether a model's sizes are its ceilings (so that it never needs to grow)."""
    K, R, A = _ceilings(cfg)
    return cfg.capacity == K and cfg.max_reg == R and cfg.top_k == A


def check_traced(state: LWPRState, caller: str, *, allocates: bool = False) -> None:
    """Refuse a run inside ``jit``/``vmap``/``scan`` that would not give the eager call's model.

    A traced run cannot grow, so it computes the eager result only at the model's ceilings
    (a run that grows equals a run started at its ceilings). ``allocates``: the caller resizes
    the model to its ceilings itself (`fit`), which needs a capacity ceiling; otherwise the
    model must already be there (`at_limits`).

    Raises:
      ValueError: saying what to call instead, while the function is being traced (before
        anything runs).
    """
    cfg = state.config
    eager = (f"call {caller} outside jit/vmap (it compiles its own chunks and grows the model "
             "between them; a batch of models fits eagerly as one: jlwpr.fit(states, X, Y))")
    if cfg.capacity_limit is None:
        raise ValueError(
            f"{caller} inside jit/vmap/scan: a traced model cannot grow, and this one has no "
            f"capacity ceiling (it holds {cfg.capacity} RF slots per output now and would grow "
            f"eagerly, so the traced run would refuse RFs the eager one keeps). Either {eager}, "
            "or give it a ceiling, init(..., capacity_limit=N), "
            + ("which a traced fit allocates" if allocates
               else "and allocate it before tracing: state = jlwpr.growth.at_limits(state)"))
    if not allocates and not at_ceilings(cfg):
        K, R, A = _ceilings(cfg)
        raise ValueError(
            f"{caller} inside jit/vmap/scan: a traced model cannot grow, and this one is below "
            f"its ceilings (capacity {cfg.capacity} of {K}, max_reg {cfg.max_reg} of {R}, "
            f"active_size {cfg.top_k} of {A}). Allocate them before tracing, "
            f"state = jlwpr.growth.at_limits(state), or {eager}")


def _host(a: Any) -> np.ndarray:
    """``a`` as a numpy array on this process, gathered from every process when it is sharded
    over several (a sweep run with ``jax.distributed``; every process must call this)."""
    if isinstance(a, jax.Array) and not a.is_fully_addressable:
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(a, tiled=True))
    return np.asarray(a)


class Gauges(NamedTuple):
    """What growth decides on, read from a state in one compiled call (`gauges`)."""

    live: np.ndarray  #: (models·n_out,) live RFs of each output of each model in the batch
    refused: np.ndarray  #: (models·n_out,) ``n_refused``
    counters: np.ndarray  #: (3,) the overflow counters (refused, saturated, capped), summed
    steps: int  #: accepted samples (``n_data``), summed over the batch
    full: int  #: the search's steps that read all slots (``n_full``), summed


@jax.jit
def _gauge_array(state: LWPRState) -> jax.Array:
    """(batch..., n_out, 6) int32: live RFs, refused, saturated, capped, n_data, n_full (the
    last two the same for every output); batch axes first, so a sharded batch stays so."""
    cfg = state.config
    active = state.store.i[..., fields(cfg).active.offset]
    live = jnp.sum(active.reshape(active.shape[:-1] + (cfg.n_out, cfg.capacity)), -1)
    each = jnp.broadcast_to(jnp.stack([state.n_data, state.search.n_full], -1)[..., None, :],
                            live.shape + (2,))
    cols = [live] + [getattr(state, k) for k in _COUNTERS]
    return jnp.concatenate([jnp.stack(cols, -1).astype(jnp.int32),
                            each.astype(jnp.int32)], -1)


def gauges(state: LWPRState) -> Gauges:
    """`Gauges` of ``state``: one compiled call and one transfer, where reading the counters
    and the live slots leaf by leaf dispatched a dozen small operations (most of an eager
    `update`'s time)."""
    a = _host(_gauge_array(state)).reshape(-1, state.config.n_out, 6)
    return Gauges(live=a[..., 0].reshape(-1), refused=a[..., 1].reshape(-1),
                  counters=a[..., 1:4].sum((0, 1)), steps=int(a[:, 0, 4].sum()),
                  full=int(a[:, 0, 5].sum()))


def _room_for(cfg, need: int, K: int, fill: float = FILL) -> int:
    """The capacity from ``K`` doubled (within the limit) until ``need`` RFs fill at most
    ``fill`` of it."""
    K_lim = _ceilings(cfg)[0]
    while need > fill * K and K < K_lim:
        K = int(min(2 * K, K_lim))
    return K


def next_sizes(cfg, before: np.ndarray, after: np.ndarray, need: int = 0) -> dict[str, int]:
    """The sizes a chunk that moved the counters from ``before`` to ``after`` needed: each size
    below its ceiling whose counter rose doubles (within the ceiling); {} if none. The capacity
    doubles further while ``need`` RFs (`capacity_need`) would fill more than ``FILL`` of it,
    so that a burst of new RFs costs one more compilation and one rerun, not one per doubling."""
    K_lim, R_lim, A_lim = _ceilings(cfg)
    rose = after > before
    out: dict[str, int] = {}
    if rose[0] and cfg.capacity < K_lim:
        out["capacity"] = _room_for(cfg, need, int(min(2 * cfg.capacity, K_lim)))
    if rose[1] and cfg.top_k < A_lim:
        A = int(min(2 * cfg.top_k, A_lim))
        out["active_size"] = A
        if A > cfg.capacity:
            out["capacity"] = max(out.get("capacity", 0), A)
    if rose[2] and cfg.max_reg < R_lim:
        out["max_reg"] = int(min(2 * cfg.max_reg, R_lim))
    return out


def run_growing(
    run: Callable[[Any], tuple[Any, Any]],
    carry: Any,
    get: Callable[[Any], LWPRState] = lambda c: c,
    put: Callable[[Any, LWPRState], Any] = lambda c, s: s,
) -> tuple[Any, Any]:
    """``run(carry)`` (one compiled chunk) on a model that grows until the chunk fits.

    ``get``/``put`` read and replace the `LWPRState` inside ``carry`` (e.g. a closed loop's
    state). If the chunk overflowed a size below its ceiling, the chunk is run again from
    ``carry`` resized (`next_sizes`), so the result is that of a model at its ceilings. The
    capacity the rerun needs is the fullest output's live RFs after the chunk plus the creations
    it refused (an estimate: a refused RF also changes what follows). After a chunk that fitted,
    the model is resized once for the next chunk: the capacity doubles (within the limit) where
    an output's live RFs plus `MARGIN` times the net number it gained in the chunk would not fit
    (`projected_need`), so that a model that is still creating RFs does not pay a rerun per
    chunk, and one that has stopped keeps its size; and the search's candidates take the size
    the chunk's full reads call for (`search_size_after`). The static config changes only
    there and in the reruns, through `resize`.
    """
    before = gauges(get(carry))
    while True:
        out_carry, out = run(carry)
        after = gauges(get(out_carry))
        need = int((after.live + after.refused - before.refused).max(initial=0))
        sizes = next_sizes(get(carry).config, before.counters, after.counters, need)
        if not sizes:
            state = get(out_carry)
            cfg = state.config
            steps, full = after.steps - before.steps, after.full - before.full
            grown = dict(
                capacity=_room_for(cfg, projected_need(before.live, after.live), cfg.capacity,
                                   fill=1.0),
                search_size=search_size_after(cfg, steps, full),
            )
            grown = {k: v for k, v in grown.items() if v != getattr(cfg, k)}
            return put(out_carry, resize(state, **grown) if grown else state), out
        carry = put(carry, resize(get(carry), **sizes))


def projected_need(before: np.ndarray, after: np.ndarray) -> int:
    """The slots the next chunk may need: the largest of each output's live RFs ``after`` a
    chunk plus `MARGIN` times what it gained in the chunk (``before``: its live RFs then)."""
    gained = np.maximum(after - before, 0)
    return int((after + MARGIN * gained).max(initial=0))


def search_size_after(cfg, steps: int, full: int) -> int:
    """The candidates per output the update's search should have after a chunk that ran at
    ``cfg``'s sizes, ``steps`` accepted samples of which ``full`` read all slots (the size
    `run_growing` resizes the model to; no result changes).

    Where more than 1/`FULL_SHARE` of the steps had to read all slots (more blocks near the
    query than the candidates hold), the candidates double while they stay within half the
    slots; beyond that, where more than half of the steps read all slots, the stream has no
    locality the boxes can use (e.g. shuffled rows, or RFs wider than the stream) and the
    search is switched off (0). Otherwise the size stays.
    """
    if not cfg.uses_search or steps <= 64 or full <= steps // FULL_SHARE:
        return cfg.search_size
    size = 2 * cfg.search_size
    if 2 * size <= cfg.capacity:
        return size
    return 0 if 2 * full > steps else cfg.search_size


def _with_search_size(state: LWPRState, size: int) -> LWPRState:
    """``state`` with ``size`` candidates and an empty box index (its counters kept)."""
    cfg = dataclasses.replace(state.config, search_size=size)
    lead = jnp.shape(state.n_data)
    search = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, lead + a.shape),
                                    empty_search(cfg, state.params.w_gen.dtype))
    search = search._replace(n_refresh=state.search.n_refresh, n_full=state.search.n_full)
    return state._replace(search=search, config=cfg)


def check_chunk(chunk: Any) -> int:
    """``chunk`` (samples per compiled chunk of a `fit`), or ValueError if it is not an
    integer >= 1."""
    if isinstance(chunk, bool) or not isinstance(chunk, int | np.integer) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    return int(chunk)


def is_traced(*trees: Any) -> bool:
    """Whether any leaf is a tracer (inside ``jit``/``vmap``, where sizes cannot grow)."""
    return any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves(trees))


def fit_chunked(
    chunk_fn: Callable[..., tuple[LWPRState, jax.Array]],
    state: LWPRState,
    X: jax.Array,
    Y: jax.Array,
    chunk: int,
) -> tuple[LWPRState, jax.Array]:
    """Feed (X, Y) through ``chunk_fn(state, X_c, Y_c, valid_c)`` in chunks of ``chunk`` rows,
    growing the model between them (`run_growing`). The last chunk is padded to the same length
    with rows marked invalid (no recompilation; ``chunk_fn`` skips them, `update.scan_valid`),
    and a stream shorter than ``chunk`` runs as one chunk padded to the next power of two, so
    streams of any length compile at most ⌊log₂(chunk)⌋ + 2 chunk lengths. ``chunk_fn``'s
    predictions, and the ones returned, are time-major: (rows, batch..., n_out)."""
    T = X.shape[0]
    n = min(chunk, 1 << max(T - 1, 0).bit_length())
    outs = []
    for start in range(0, T, n):
        xs, ys = X[start : start + n], Y[start : start + n]
        m = xs.shape[0]
        valid = jnp.arange(n) < m
        if m < n:
            xs = jnp.concatenate([xs, jnp.zeros((n - m,) + xs.shape[1:], xs.dtype)])
            ys = jnp.concatenate([ys, jnp.zeros((n - m,) + ys.shape[1:], ys.dtype)])
        state, yp = run_growing(lambda s, xs=xs, ys=ys, v=valid: chunk_fn(s, xs, ys, v), state)
        outs.append(yp[:m])  # time-major: (rows, batch..., n_out)
    if not outs:
        shape = (0,) + jnp.shape(state.n_data) + (state.config.n_out,)
        return state, jnp.zeros(shape, state.params.w_gen.dtype)
    return state, jnp.concatenate(outs)
