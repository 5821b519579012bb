"""The packed store: every RF of a model in the rows of a few contiguous blocks, gathered and
scattered by slot (docs/algorithm.md §8)."""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import kernels
from .config import LWPRConfig
from .params import LWPRParams, make_params
from .rf import RFState, empty_rf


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
    one = jax.eval_shape(lambda: empty_rf(cfg, params, jnp.float32))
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


def slot_bytes(cfg: LWPRConfig, itemsize: int) -> int:
    """Bytes of one RF slot of a store for ``cfg`` with floats of ``itemsize`` bytes."""
    width = {b: 0 for b in RFStore._fields}
    for f in layout(cfg).fields:
        width[f.block] += math.prod(f.shape)
    return (width["f"] + width["c"] + width["D"] + width["lin"]) * itemsize + 4 * width["i"]


@functools.cache
def fields(cfg: LWPRConfig) -> RFState:
    """The :class:`Field` of every RF leaf, as an :class:`RFState` of fields (static)."""
    lay = layout(cfg)
    return jax.tree_util.tree_unflatten(lay.treedef, lay.fields)


def empty_store(cfg: LWPRConfig, params: LWPRParams, dtype: Any) -> RFStore:
    """Packed all-empty RF slots, leading axis n_out·K_max."""
    one = layout(cfg).pack(empty_rf(cfg, params, dtype), dtype)
    n = cfg.n_out * cfg.capacity
    return jax.tree_util.tree_map(
        lambda a: jnp.broadcast_to(a, (n,) + a.shape[-1:]) + jnp.zeros((), a.dtype), one
    )


PREFIX_MIN = 256  #: the smallest prefix of slots a pass reads (`prefix_sizes`).


def prefix_sizes(capacity: int) -> tuple[int, ...]:
    """The slot counts per output a pass over the live prefix may read (`on_live`):
    256 · 2ʲ below the capacity, then the capacity (so at most twice the live extent)."""
    sizes, p = [], PREFIX_MIN
    while p < capacity:
        sizes.append(p)
        p *= 2
    return (*sizes, capacity)


def live_end(cfg: LWPRConfig, store: Any) -> jax.Array:
    """The number of leading slots per output that holds every live RF (the largest over the
    outputs; 0 if none is live), a () int32."""
    K = cfg.capacity
    active = store.i[:, fields(cfg).active.offset].reshape(cfg.n_out, K) != 0
    return jnp.max(jnp.where(active, jnp.arange(1, K + 1, dtype=jnp.int32), 0))


def leading(cfg: LWPRConfig, store: Any, size: int) -> tuple[LWPRConfig, Any]:
    """The first ``size`` slots of every output: the config and store of a model whose capacity
    is ``size`` (the rows stay output-major)."""
    O, K = cfg.n_out, cfg.capacity
    rows = jax.tree_util.tree_map(
        lambda a: a.reshape(O, K, a.shape[-1])[:, :size].reshape(O * size, a.shape[-1]), store)
    return dataclasses.replace(cfg, capacity=size), rows


def on_live(cfg: LWPRConfig, store: Any, fn: Any) -> Any:
    """``fn(cfg', store')`` on the leading slots that hold every live RF (`live_end`), rounded
    up to a size of `prefix_sizes`: one ``lax.switch`` branch per size, so a pass costs what the
    live RFs need, not the allocation (``cfg.live_prefix``; else on all slots). ``fn``'s
    result must not depend on the slot count (pad per-slot results to the capacity)."""
    sizes = prefix_sizes(cfg.capacity) if cfg.live_prefix else (cfg.capacity,)
    if len(sizes) == 1:
        return fn(cfg, store)
    j = jnp.searchsorted(jnp.asarray(sizes, jnp.int32), live_end(cfg, store))
    branches = [functools.partial(lambda size, s: fn(*leading(cfg, s, size)), size)
                for size in sizes]
    return jax.lax.switch(j, branches, store)


def store_distances(cfg: LWPRConfig, store: Any, x: jax.Array) -> jax.Array:
    """Distances q of all slots at the normalised input x̂, (n_out, K_max); +inf where empty.

    One pass over the centre and metric blocks of the packed store (`kernels.distances`), over
    the live prefix (`on_live`); the slots beyond it are empty.
    """
    K = cfg.capacity

    def pass_(cfg: LWPRConfig, store: Any) -> jax.Array:
        O, P = cfg.n_out, cfg.capacity
        active = store.i[:, fields(cfg).active.offset].reshape(O, P) != 0
        D = store.D.reshape((O, P) + cfg.metric_shape)
        q = jax.vmap(lambda c, D, a: kernels.distances(c, D, a, x, cfg.diag_only))(
            store.c.reshape(O, P, cfg.n_in), D, active)
        return jnp.pad(q, ((0, 0), (0, K - P)), constant_values=jnp.inf)

    return on_live(cfg, store, pass_)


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
