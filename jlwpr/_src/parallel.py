"""Outputs learned in parallel: a multi-output model split into groups, one per device (docs/algorithm.md §1).

Each output has its own RF set and its own update, so a model of O outputs is exactly G models of
O/G outputs each. `split_outputs` stacks the G models on a leading axis, `merge_outputs` undoes
it, and `fit_parallel` runs each group's chunks on its own device (`jax.shard_map` over a 1-D
mesh of the group axis; each device runs the unbatched update of `fit`): on a CPU split into
host devices (``--xla_force_host_platform_device_count``, `dynamics.runtime.host_devices`)
every core learns its share of the outputs.

The split model learns what the whole one does. A sample with a non-finite entry in x or in any
output's y is skipped by the whole model; `fit_parallel` therefore marks such a sample's x
non-finite for every group, so that all groups skip it and the merged counters equal `fit`'s
(the sample counted once in ``n_skipped``). A split model fitted by hand (``vmap(fit)`` over the
groups) skips a sample only in the groups whose y is not finite; `merge_outputs` then takes the
smallest ``n_data`` and the largest ``n_skipped`` of the groups.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from . import grow
from .checks import as_stream
from .state import LWPRState, empty_search
from .update import fit, fit_chunk

_WHOLE = ("store", "params", "n_data", "n_skipped", "search", "config")  #: not per-output counters


def _per_output(state: LWPRState) -> tuple[str, ...]:
    """The per-output (n_out,) counters of the state (n_refused, n_pruned, ...)."""
    return tuple(k for k in state._fields if k not in _WHOLE)


def _check_unbatched(state: LWPRState) -> None:
    if jnp.ndim(state.n_data) != 0:
        raise ValueError(
            "expected a single model, not a batch of models "
            f"(n_data has shape {jnp.shape(state.n_data)})"
        )


def split_outputs(state: LWPRState, groups: int) -> LWPRState:
    """The model as ``groups`` models of n_out/groups consecutive outputs, stacked on axis 0.

    Raises:
      ValueError: if ``groups`` does not divide n_out, or ``state`` is itself a batch.
    """
    _check_unbatched(state)
    n_out = state.config.n_out
    if groups < 1 or n_out % groups:
        raise ValueError(f"{groups} groups do not divide the {n_out} outputs")
    per = n_out // groups

    def stack(a: jax.Array) -> jax.Array:
        return jnp.broadcast_to(a, (groups,) + jnp.shape(a))

    store = jax.tree_util.tree_map(
        lambda a: a.reshape((groups, a.shape[0] // groups) + a.shape[1:]), state.store
    )
    params = jax.tree_util.tree_map(stack, state.params)
    params = params._replace(norm_out=state.params.norm_out.reshape(groups, per))
    counters = {k: getattr(state, k).reshape(groups, per) for k in _per_output(state)}
    cfg = dataclasses.replace(state.config, n_out=per)
    return state._replace(
        store=store,
        params=params,
        n_data=stack(state.n_data),
        n_skipped=stack(state.n_skipped),
        search=jax.tree_util.tree_map(stack, empty_search(cfg, state.params.w_gen.dtype)),
        config=cfg,
        **counters,
    )


def merge_outputs(stacked: LWPRState) -> LWPRState:
    """The inverse of `split_outputs`: one model of all the groups' outputs, in order."""
    groups = jnp.shape(stacked.n_data)[0]
    store = jax.tree_util.tree_map(
        lambda a: a.reshape((a.shape[0] * a.shape[1],) + a.shape[2:]), stacked.store
    )
    params = jax.tree_util.tree_map(lambda a: a[0], stacked.params)
    params = params._replace(norm_out=stacked.params.norm_out.reshape(-1))
    counters = {k: getattr(stacked, k).reshape(-1) for k in _per_output(stacked)}
    cfg = dataclasses.replace(stacked.config, n_out=stacked.config.n_out * groups)
    return stacked._replace(
        store=store,
        params=params,
        n_data=jnp.min(stacked.n_data),
        n_skipped=jnp.max(stacked.n_skipped),
        search=empty_search(cfg, params.w_gen.dtype),
        config=cfg,
        **counters,
    )


@functools.cache
def _sharded_fit(devices: tuple[jax.Device, ...]):
    """``fit_chunk`` of each group on its own device: a `jax.shard_map` over the group axis,
    in which every device runs the unbatched chunk on its one group (a ``vmap`` over the
    groups would turn the update's branches and its loop over active blocks into selects and
    runs of the longest group's trips)."""
    mesh = Mesh(np.asarray(devices), ("outputs",))
    split = NamedSharding(mesh, PartitionSpec("outputs"))
    g, whole = PartitionSpec("outputs"), PartitionSpec()

    def local(state, X, Y, valid):  # this device's block: one group, on a leading axis of 1
        out, yp = fit_chunk(jax.tree_util.tree_map(lambda a: a[0], state), X, Y[0], valid)
        return jax.tree_util.tree_map(lambda a: a[None], (out, yp))

    # no collectives: each device's result is its own (``check_vma`` would ask the update's
    # branches to mark every constant as varying over devices)
    fitted = jax.jit(jax.shard_map(local, mesh=mesh, in_specs=(g, whole, g, whole),
                                   out_specs=(g, g), check_vma=False))

    def run(state, X, Y, valid):
        # a state resized between chunks holds new arrays, and an empty one (the store's
        # ``lin`` without the linear cache) is not split: place every leaf on the groups' devices
        return fitted(jax.device_put(state, split), X, Y, valid)

    return run


def groups_for(n_out: int, n_devices: int) -> int:
    """The largest number of groups ≤ ``n_devices`` that divides ``n_out``."""
    return max(g for g in range(1, min(n_out, n_devices) + 1) if n_out % g == 0)


def fit_parallel(
    state: LWPRState,
    X: jax.Array,
    Y: jax.Array,
    *,
    devices: Sequence[jax.Device] | None = None,
    chunk: int = grow.DEFAULT_CHUNK,
) -> tuple[LWPRState, jax.Array]:
    """`fit` with the outputs split over ``devices`` (default: all of `jax.devices()`).

    The outputs are split into G = `groups_for`(n_out, len(devices)) groups, one per device;
    with one device this is `fit`. Compiled once per device set and model shape; the groups
    grow together between chunks, as in `fit`. As in `fit`, a sample with any non-finite entry
    in x or y is skipped by every output and counted once in ``n_skipped``.

    Args:
      state: an unbatched model.
      X: (T, n_in) inputs; Y: (T, n_out) targets (or (T,) for one output).

    Returns:
      (state, Yp): the merged model and the (T, n_out) a-posteriori predictions.

    Raises:
      ValueError: on a batched model, complex or non-numeric data or mismatched shapes.
    """
    _check_unbatched(state)
    cfg = state.config
    X, Y = as_stream(cfg, X, Y, state.params.w_gen.dtype)
    devices = tuple(jax.devices() if devices is None else devices)
    groups = groups_for(cfg.n_out, len(devices))
    if groups == 1:
        return fit(state, X, Y, chunk=chunk)
    # a sample non-finite anywhere is skipped by every group, as by the whole model
    ok = jnp.all(jnp.isfinite(X), 1) & jnp.all(jnp.isfinite(Y), 1)
    X = jnp.where(ok[:, None], X, jnp.nan)
    sharded = _sharded_fit(devices[:groups])

    def chunk_fn(s, xs, ys, valid):  # ys: (T, G, n_out/G), time-major for the chunks
        out, yp = sharded(s, xs, jnp.moveaxis(ys, 1, 0), valid)
        return out, jnp.moveaxis(yp, 0, 1)

    Yt = Y.reshape(Y.shape[0], groups, -1)
    out, Yp = grow.fit_chunked(chunk_fn, split_outputs(state, groups), X, Yt, chunk)
    return merge_outputs(out), Yp.reshape(Y.shape)
