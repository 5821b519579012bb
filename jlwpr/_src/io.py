"""Saving and loading models as portable ``.npz`` files with a format version."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import zipfile
import zlib
from collections.abc import Iterator
from typing import IO, Any

import jax
import jax.numpy as jnp
import numpy as np

from .config import make_config
from .params import make_params
from .state import LWPRState, empty_search, init
from .store import empty_store

FORMAT_VERSION = 4
_NEW_PARAMS = ("kappa", "metric_rate")  #: the hyperparameters files before format 4 lack
_LIN_LEAF = 4  #: index of ``store.lin`` among the leaves (format 1 files lack it)
_OWN = ("store", "params", "config")  #: the fields that are not counters


def _field_leaves(state: LWPRState) -> list[tuple[str, int]]:
    """(name, number of leaves) of every field of the state, in order."""
    return [(k, len(jax.tree_util.tree_leaves(getattr(state, k)))) for k in state._fields]


def _target(path: str | os.PathLike) -> str:
    """The file ``save`` writes: ``path`` itself; refuses a directory or a missing folder."""
    p = os.fspath(path)
    if os.path.isdir(p):
        raise ValueError(f"save: {p!r} is a directory; give a file name such as {p!r}/model.npz")
    folder = os.path.dirname(os.path.abspath(p))
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"save: the folder {folder!r} of {p!r} does not exist")
    return p


def save(path: str | os.PathLike, state: LWPRState) -> None:
    """Write ``state`` to ``path`` (an ``.npz`` holding every leaf bit-exactly and the config).

    The file is written to a temporary file in the same folder and moved over ``path`` in one
    ``os.replace``: a process killed while saving leaves the previous file (or none), never a
    partial one.

    Args:
      path: file name, written as given (`load` reads it by the same name; ``.npz`` is the
        usual suffix, not added).
      state: the model (possibly with leading batch axes on its leaves).

    Raises:
      ValueError: if ``path`` is an existing directory.
      FileNotFoundError: if its folder does not exist.
    """
    target = _target(path)
    cfg = state.config
    leaves, treedef = jax.tree_util.tree_flatten(state)
    meta = dict(
        format_version=FORMAT_VERSION,
        library="jlwpr",
        config=cfg.to_dict(),
        dtype=str(jnp.result_type(state.params.w_gen)),
        n_leaves=len(leaves),
        fields=_field_leaves(state),
        treedef=str(treedef),
    )
    arrays = {f"leaf_{i:04d}": np.asarray(leaf) for i, leaf in enumerate(leaves)}
    with atomic_file(target, "wb") as f:
        np.savez(f, __meta__=np.asarray(json.dumps(meta)), **arrays)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike, mode: str = "w") -> Iterator[IO]:
    """A file to write ``path`` through atomically (``mode``: ``"w"`` text, ``"wb"`` binary).

    What is written goes to a temporary file in ``path``'s folder (``.NAME.<pid>.<token>.tmp``,
    created with the permissions of an ordinary new file), flushed to disk and moved over
    ``path`` in one ``os.replace`` when the block ends; if the block raises, or the process is
    killed, the temporary file goes and ``path`` keeps its previous content (or stays absent),
    never a partial one. Text is written as given (``newline=""``). The one writer of
    `jlwpr.save` and of ``sweeps``' reports and results.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_file: mode must be 'w' or 'wb', got {mode!r}")
    target = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(target))
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)
    while True:
        tmp = os.path.join(folder, f".{os.path.basename(target)}.{os.getpid()}."
                                   f"{secrets.token_hex(4)}.tmp")
        try:
            fd = os.open(tmp, flags, 0o666)
            break
        except FileExistsError:
            continue
    try:
        with os.fdopen(fd, mode, **({} if "b" in mode else dict(newline="", encoding="utf-8"))) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


#: what numpy raises, besides ValueError, for a damaged archive (truncated, edited, a member
#: missing or corrupt)
_DAMAGED = (OSError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)


def _read(path: str | os.PathLike) -> tuple[dict[str, Any], list[np.ndarray]]:
    p = os.fspath(path)
    if not os.path.exists(p):
        raise FileNotFoundError(f"load: no such file {p!r}")
    try:
        return _read_archive(p)
    except _DAMAGED as err:
        raise ValueError(f"{p!r} is not a readable jlwpr model file (damaged or truncated: "
                         f"{type(err).__name__}: {err})") from err


def _read_archive(p: str) -> tuple[dict[str, Any], list[np.ndarray]]:
    """The metadata and leaves of the archive ``p`` (ValueError, or numpy's own error where
    the archive is damaged)."""
    try:
        f = np.load(p, allow_pickle=False)
    except (OSError, ValueError, EOFError) as err:
        raise ValueError(f"{p!r} is not a jlwpr model file (not a readable .npz): {err}") from err
    if not isinstance(f, np.lib.npyio.NpzFile):
        raise ValueError(f"{p!r} is not a jlwpr model file (a .npy array, not an .npz)")
    with f:
        if "__meta__" not in f.files:
            raise ValueError(f"{p!r} is not a jlwpr model file (no __meta__ record)")
        try:
            meta = json.loads(str(f["__meta__"]))
        except ValueError as err:
            raise ValueError(f"{p!r} is not a jlwpr model file (bad __meta__)") from err
        if not isinstance(meta, dict) or meta.get("library", "jlwpr") != "jlwpr":
            raise ValueError(f"{p!r} is not a jlwpr model file")
        version = meta.get("format_version")
        if version not in (1, 2, 3, FORMAT_VERSION):
            raise ValueError(f"unsupported jlwpr file format {version}")
        n = meta.get("n_leaves")
        if not isinstance(n, int) or isinstance(n, bool) or n < 0 or "config" not in meta:
            raise ValueError(f"{p!r} is not a jlwpr model file (bad __meta__ record)")
        leaves = [f[f"leaf_{i:04d}"] for i in range(n)]
    return meta, leaves


def load(path: str | os.PathLike) -> LWPRState:
    """Read a model written by :func:`save`; ``load(save(s))`` is bit-identical to ``s``.

    Files of format 1 (before ``linear_cache``, whose store has no ``lin`` block) are read
    too, as models without the cache; so are files written before a counter was added to
    `LWPRState` (formats 1 and 2 by position, format 3 by field name): the missing counter
    starts at zero. Files before format 4 lack the hyperparameters ``kappa`` and
    ``metric_rate``: they load with the defaults (κ = 1 was the only value such a model used
    without `prior_learner`'s argument, which the file did not record either).

    Args:
      path: the ``.npz`` file.

    Returns:
      The model.

    Raises:
      ValueError: on a file that is not a jlwpr model or is damaged (truncated, edited), an
        unknown format version, a model in float64 while JAX's x64 mode is off, a structure
        mismatch, or hyperparameters out of their ranges (`make_params`'s checks).
      FileNotFoundError: if there is no such file.
    """
    meta, leaves = _read(path)
    version = meta["format_version"]
    if version == 1:  # no store.lin block: a model without linear_cache, whose block is empty
        leaves.insert(_LIN_LEAF, np.zeros(leaves[0].shape[:-1] + (0,), leaves[0].dtype))
    c = dict(meta["config"])
    if meta.get("custom_metric_optimizer"):
        raise ValueError("this model used a metric optimizer given as a Python callable, which "
                         "files before format 4 did not store; it cannot be loaded")
    dtype = np.dtype(meta["dtype"])
    if dtype.itemsize == 8 and not jax.config.jax_enable_x64:
        raise ValueError(
            f"this model was saved in {dtype}, but JAX's x64 mode is off "
            "(jax_enable_x64=False), so its arrays would be silently cast to float32: enable x64 "
            "first (jax.config.update('jax_enable_x64', True), or dynamics.runtime.configure())"
        )
    if "reg_limit" not in c:  # written before sizes could grow: its sizes were fixed
        c.update(capacity_limit=c["capacity"], reg_limit=c["max_reg"],
                 active_limit=c["active_size"])
    cfg = make_config(**c)
    # the counters' shapes from `init`, the store's from the saved config
    template = init(cfg.n_in, cfg.n_out, diag_only=cfg.diag_only,
                    metric_optimizer=cfg.metric_optimizer, dtype=dtype)
    template = template._replace(store=empty_store(cfg, template.params, dtype),
                                 search=empty_search(cfg, dtype), config=cfg)
    parts = _by_field(meta, leaves, template)
    out = []
    for name in template._fields:
        if name == "config":
            out.append(cfg)
            continue
        t_leaves, t_def = jax.tree_util.tree_flatten(getattr(template, name))
        got = parts.get(name)
        if name == "search" and got is not None and not _fits(got, t_leaves):
            got = None  # the search index of an earlier design (derived: it is rebuilt)
        if got is None:  # a field this file predates: a zero counter or an empty search
            batch = parts["n_data"][0].shape
            fill = np.asarray if name == "search" else np.zeros_like
            got = [np.broadcast_to(fill(t), batch + np.shape(t)) for t in t_leaves]
        if name == "params" and len(got) == len(t_leaves) - len(_NEW_PARAMS):
            batch = got[0].shape[: got[0].ndim - np.ndim(t_leaves[0])]
            got = got + [np.broadcast_to(np.asarray(t), batch) for t in t_leaves[len(got):]]
        if len(got) != len(t_leaves):
            raise ValueError(f"file does not match the model structure (field {name})")
        for t, a in zip(t_leaves, got, strict=True):
            t_shape = np.shape(t)
            if a.shape[a.ndim - len(t_shape) :] != t_shape or a.dtype != np.asarray(t).dtype:
                raise ValueError(
                    f"{name}: leaf shape/dtype mismatch: {a.shape} {a.dtype} vs {t_shape}"
                )
        out.append(jax.tree_util.tree_unflatten(t_def, [jnp.asarray(a) for a in got]))
    state = LWPRState(*out)
    _check_loaded_params(path, state)
    return state


def _check_loaded_params(path: str | os.PathLike, state: LWPRState) -> None:
    """Validate every model's hyperparameters in a loaded state (a file edited by hand),
    as `make_params` validates them, or ValueError naming the file."""
    cfg = state.config
    leaves = {k: np.asarray(v, np.float64) for k, v in state.params._asdict().items()}
    batch = leaves["w_gen"].shape
    for idx in np.ndindex(batch):
        one = {k: v[idx] for k, v in leaves.items() if k != "init_M"}
        try:
            make_params(cfg.n_in, cfg.n_out, diag_only=cfg.diag_only, **one)
        except ValueError as err:
            which = f" (model {idx})" if batch else ""
            raise ValueError(f"{os.fspath(path)!r}: invalid hyperparameters{which}: {err}") from err


def _fits(got: list[np.ndarray], t_leaves: list) -> bool:
    """Whether a file's leaves have the template leaves' trailing shapes and dtypes."""
    return len(got) == len(t_leaves) and all(
        a.shape[a.ndim - np.ndim(t):] == np.shape(t) and a.dtype == np.asarray(t).dtype
        for a, t in zip(got, t_leaves, strict=True))


def _by_field(meta: dict, leaves: list[np.ndarray], template: LWPRState) -> dict[str, list]:
    """The file's leaves grouped by state field: by the recorded names (format 3), else by
    position in the template's field order (older files; trailing counters may be missing)."""
    fields = meta.get("fields") if meta["format_version"] >= 3 else None
    if fields is None:
        fields, left = [], len(leaves)
        for name, n in _field_leaves(template):
            n -= len(_NEW_PARAMS) if name == "params" else 0
            # the search cache is newer than format 2, and derived: it starts invalid
            if name not in ("config", "search") and left > 0:
                fields.append((name, n))
                left -= n
        if left != 0:
            raise ValueError("file does not match the model structure")
    out, i = {}, 0
    for name, n in fields:
        out[name] = leaves[i : i + n]
        i += n
    if i != len(leaves):
        raise ValueError("file does not match the model structure")
    missing = [k for k in template._fields if k not in out and k != "config"]
    if any(k in _OWN for k in missing):
        raise ValueError(f"file does not match the model structure (no {missing})")
    return out
