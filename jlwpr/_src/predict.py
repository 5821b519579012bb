"""Prediction with the cutoff, confidence bounds and the Jacobian (docs/algorithm.md §4)."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import active as active_lib
from . import grow, kernels
from .checks import check_cutoff, check_input_array
from .config import LWPRConfig
from .rf import RFState, project, used_directions
from .state import LWPRState
from .store import RFStore, fields, layout, on_live, store_distances, take_rows


def rf_predict(
    cfg: LWPRConfig, rf: RFState, x: jax.Array, w: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """One RF's prediction ŷ_k = β0 + Σ_{j≤R'} β_j s_j at x̂ and its variance σ_k² (docs/algorithm.md §4).

    σ_k² = sum_e_cv2_{R'} / (sum_w_{R'} − SSp) · (1 + w Σ_{j≤R'} s_j² / SSs2_j).
    """
    r_used, use = used_directions(rf, cfg.n_in)
    xt = x - rf.mean_x
    s, _ = project(rf.U, rf.P, xt, use)
    yk = rf.beta0 + jnp.sum(jnp.where(use, rf.beta * s, 0.0))
    i = jnp.maximum(r_used - 1, 0)
    SSs2 = jnp.where(use, rf.SSs2, 1.0)
    s2 = jnp.sum(jnp.where(use, s * s / SSs2, 0.0))
    sigma2 = rf.sum_e_cv2[i] / (rf.sum_w[i] - rf.SSp) * (1.0 + w * s2)
    return yk, sigma2


def _reduce(
    yk: jax.Array, sig2: jax.Array, wk: jax.Array, trust: jax.Array, cutoff: jax.Array, O: int,
    A: int,
) -> tuple[jax.Array, jax.Array]:
    """Weighted prediction and confidence from the candidates' ŷ_k, σ_k², w_k (docs/algorithm.md §4)."""
    contrib = ((wk > cutoff) & trust).reshape(O, A)
    wk, yk, sig2 = wk.reshape(O, A), yk.reshape(O, A), sig2.reshape(O, A)
    wc = jnp.where(contrib, wk, 0.0)
    sw = jnp.sum(wc, 1)
    has = sw > 0
    sw_safe = jnp.where(has, sw, 1.0)
    yk = jnp.where(contrib, yk, 0.0)
    swy = jnp.sum(wc * yk, 1)
    yp = jnp.where(has, swy / sw_safe, 0.0)
    sig2 = jnp.where(contrib, sig2, 0.0)
    var = jnp.abs(jnp.sum(wc * sig2, 1) + jnp.sum(wc * yk * yk, 1) - swy * swy / sw_safe)
    conf = jnp.where(has, jnp.sqrt(var) / sw_safe, 1e20)
    return yp, conf


def _combine(
    cfg: LWPRConfig, sub: RFState, wk: jax.Array, x: jax.Array, cutoff: jax.Array, O: int, A: int
) -> tuple[jax.Array, jax.Array]:
    """Weighted prediction and confidence of the (O·A) candidate RFs ``sub`` (docs/algorithm.md §4)."""
    yk, sig2 = jax.vmap(lambda rf, ww: rf_predict(cfg, rf, x, ww))(sub, wk)
    return _reduce(yk, sig2, wk, sub.trustworthy, cutoff, O, A)


def _combine_rows(
    cfg: LWPRConfig, store: RFStore, wk: jax.Array, x: jax.Array, cutoff: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """`_combine` over all O·K slots of the packed store, computed column by column.

    The same formulas as `rf_predict`, written on (O·K,) columns sliced from the packed rows, so
    that XLA reads only the fields the prediction needs straight from the store (one loop fusion;
    unpacking the store's fields would copy them, and the batched dots of `project` are separate
    library calls). The dot products are summed in index order (round-off against `rf_predict`).
    """
    N, R, O, K = cfg.n_in, cfg.max_reg, cfg.n_out, cfg.capacity
    F = fields(cfg)

    def col(fl: Any, k: int = 0) -> jax.Array:
        return getattr(store, fl.block)[:, fl.offset + k]

    n_reg, seeded = col(F.n_reg), col(F.seeded) != 0
    last = jnp.maximum(n_reg - 1, 0)
    nd_last = col(F.n_data, 0)
    for j in range(1, R):
        nd_last = jnp.where(last == j, col(F.n_data, j), nd_last)
    trusted = (nd_last > 2 * N) | (seeded & (n_reg == 1))
    r_used = n_reg - jnp.where(trusted, 0, 1)
    z = [x[n] - col(F.mean_x, n) for n in range(N)]
    zero = jnp.zeros((), x.dtype)
    ys, s2, i_last = zero, zero, jnp.maximum(r_used - 1, 0)
    for j in range(R):
        use = j < r_used
        dot = col(F.U, j * N) * z[0]
        for n in range(1, N):
            dot = dot + col(F.U, j * N + n) * z[n]
        s = jnp.where(use, dot, zero)
        ys = ys + jnp.where(use, col(F.beta, j) * s, zero)
        s2 = s2 + jnp.where(use, s * s / jnp.where(use, col(F.SSs2, j), 1.0), zero)
        if j < R - 1:
            z = [z[n] - col(F.P, j * N + n) * s for n in range(N)]
    yk = col(F.beta0) + ys
    e_cv2, sum_w = col(F.sum_e_cv2, 0), col(F.sum_w, 0)
    for j in range(1, R):
        e_cv2 = jnp.where(i_last == j, col(F.sum_e_cv2, j), e_cv2)
        sum_w = jnp.where(i_last == j, col(F.sum_w, j), sum_w)
    sig2 = e_cv2 / (sum_w - col(F.SSp)) * (1.0 + wk * s2)
    return _reduce(yk, sig2, wk, col(F.trustworthy) != 0, cutoff, O, K)


def slot_sums(
    cfg: LWPRConfig,
    store: RFStore,
    x: jax.Array,
    cutoff: jax.Array,
    slots: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """One pass over all slots at x̂: per output (q_min, Σ w_k, Σ w_k ŷ_k), each (n_out,).

    q_k = (x̂ − c_k)ᵀ D_k (x̂ − c_k) and w_k = w(q_k) over the live slots (q_min = +inf if none);
    the sums run over the trustworthy slots with w_k > cutoff, with each slot's cached linear
    model ŷ_k = a_k + b_kᵀ(x̂ − c_k) (``rf.lin``). The three are one variadic reduction, so that
    every read of the store happens in it: a caller that then writes the store in place (an RF
    created at x̂) needs no copy of the old one. The pass reads the live prefix (`on_live`);
    with ``slots`` ((n_out, C) slot indices, -1: none; the search's candidates) only those.
    """
    if slots is None:
        return on_live(cfg, store, lambda c, s: _sums(c, s, x, cutoff, None))
    rows = (jnp.maximum(slots, 0) + (jnp.arange(cfg.n_out, dtype=jnp.int32)
                                     * cfg.capacity)[:, None])
    store = jax.tree_util.tree_map(lambda a: a[rows.reshape(-1)], store)  # fillers repeat
    return _sums(dataclasses.replace(cfg, capacity=slots.shape[1]), store, x, cutoff, slots)


def _sums(cfg: LWPRConfig, store: RFStore, x: jax.Array, cutoff: jax.Array,
          slots: jax.Array | None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """`slot_sums` over every row of ``store`` ((n_out·K, ·), K = ``cfg.capacity``); rows
    whose ``slots`` entry is -1 are none."""
    O, K, N = cfg.n_out, cfg.capacity, cfg.n_in
    F = fields(cfg)
    active = store.i[:, F.active.offset] != 0
    if slots is not None:
        active = active & (slots.reshape(-1) >= 0)
    trust = store.i[:, F.trustworthy.offset] != 0
    c, lin = store.c, store.lin
    if cfg.diag_only:
        # unrolled over the N columns, as `kernels.distances`: one elementwise loop
        q, yk = jnp.zeros_like(c[:, 0]), lin[:, 0]
        for n in range(N):
            dx = x[n] - c[:, n]
            q = q + store.D[:, n] * dx * dx
            yk = yk + lin[:, 1 + n] * dx
    else:
        dx = x[None, :] - c
        q = jnp.einsum("kn,knm,km->k", dx, store.D.reshape((-1, N, N)), dx)
        yk = lin[:, 0] + jnp.sum(lin[:, 1:] * dx, axis=1)
    zero = jnp.zeros((), q.dtype)
    w = kernels.kernel(jnp.where(active, q, zero), cfg.kernel)[0]
    w = jnp.where(active & trust & (w > cutoff), w, zero)
    q = jnp.where(active, q, jnp.inf)
    wy = jnp.where(w > 0, w * yk, zero)

    def combine(a, b):
        return jnp.minimum(a[0], b[0]), a[1] + b[1], a[2] + b[2]

    ops = tuple(v.reshape(O, K) for v in (q, w, wy))
    inits = (jnp.asarray(jnp.inf, q.dtype), zero, zero)
    return jax.lax.reduce(ops, inits, combine, (1,))


def weighted_mean(sw: jax.Array, swy: jax.Array) -> jax.Array:
    """ŷ = Σ w ŷ_k / Σ w, 0 where Σ w = 0 (docs/algorithm.md §4)."""
    has = sw > 0
    return jnp.where(has, swy / jnp.where(has, sw, 1.0), 0.0)


def predict_store(
    cfg: LWPRConfig,
    store: RFStore,
    x: jax.Array,
    cutoff: jax.Array,
    dense: bool,
    conf: bool = True,
    q: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array | None, jax.Array]:
    """All outputs' normalised prediction, confidence and w_max at normalised x̂ (docs/algorithm.md §4).

    RFs with w > cutoff that are trustworthy contribute ŷ = Σ w_k ŷ_k / Σ w_k (0 if none);
    conf = sqrt(|Σ w σ² + Σ w ŷ_k² − (Σ w ŷ_k)²/Σ w|) / Σ w (1e20 if none).

    Without ``conf`` and with ``cfg.linear_cache`` the prediction is one pass over all slots'
    cached linear models (`slot_sums`; ``dense`` is then moot). Otherwise, unless ``dense``,
    only an active set of ``cfg.top_k`` RFs per output is visited; when more RFs than that
    have w > cutoff, it falls back to visiting all of them (exact either way); ``q``
    optionally gives the (n_out, K_max) distances of all slots at x̂, when the caller has them.

    Returns:
      (ŷ, conf, w_max), each (n_out,); conf is None on the one-pass path.
    """
    lay = layout(cfg)
    O, K, A = cfg.n_out, cfg.capacity, cfg.top_k

    def weights(qq: jax.Array, ok: jax.Array) -> jax.Array:
        return jnp.where(ok, kernels.kernel(jnp.where(ok, qq, 0.0), cfg.kernel)[0], 0.0)

    if not conf and cfg.linear_cache:
        qmin, sw, swy = slot_sums(cfg, store, x, cutoff)
        return weighted_mean(sw, swy), None, weights(qmin, jnp.isfinite(qmin))
    if q is None:
        q = store_distances(cfg, store, x)
    live = jnp.isfinite(q)
    qmin = jnp.min(q, 1)
    w_max = weights(qmin, jnp.isfinite(qmin))

    def all_rfs(_: Any) -> tuple[jax.Array, jax.Array]:
        return _combine_rows(cfg, store, weights(q, live).reshape(-1), x, cutoff)

    if dense or A >= K:
        yp, cf = all_rfs(None)
        return yp, cf, w_max
    score = jnp.where(live, -q, -jnp.finfo(q.dtype).max)
    q_thr = jnp.minimum(kernels.q_threshold(cutoff, cfg.kernel), 0.5 * jnp.finfo(q.dtype).max)
    # inactive slots never count; the selection itself is needed only in the active-set branch
    n_above = jnp.sum(score > -q_thr, axis=1, dtype=jnp.int32)

    def active_set(_: Any) -> tuple[jax.Array, jax.Array]:
        idx, _ = active_lib.select_active(score, A, -q_thr)
        g = (jnp.maximum(idx, 0) + (jnp.arange(O, dtype=jnp.int32) * K)[:, None]).reshape(-1)
        sub = lay.unpack(take_rows(store, g))
        qs = active_lib.take_entries(q, idx, jnp.inf).reshape(-1)
        return _combine(cfg, sub, weights(qs, jnp.isfinite(qs)), x, cutoff, O, A)

    yp, cf = jax.lax.cond(jnp.any(n_above > A), all_rfs, active_set, None)
    return yp, cf, w_max


def predict_one(state: LWPRState, x: jax.Array, cutoff: Any, dense: bool, conf: bool = True):
    """(ŷ, conf, w_max) of one raw query x in raw units (conf None without ``conf``)."""
    cfg, p = state.config, state.params
    dt = p.w_gen.dtype
    x = jnp.asarray(x, dt)
    xn = x / p.norm_in
    yp, cf, w_max = predict_store(cfg, state.store, xn, cutoff, dense, conf)
    return yp * p.norm_out, None if cf is None else cf * p.norm_out, w_max


BLOCK = 256  #: queries per compiled call of a batched `predict`.


@functools.partial(jax.jit, static_argnames=("conf", "dense"))
def _predict_batch(state: LWPRState, x: jax.Array, cutoff: Any, dense: bool, conf: bool):
    """(yp, conf, w_max) of the (B, n_in) queries ``x``, one after the other (``lax.map``:
    memory O(capacity) whatever B; with ``conf`` each query keeps its active-set branch).

    The queries share the live prefix (`on_live`), chosen once outside the map (a switch
    inside it fails to compile on XLA's CPU backend at some sizes)."""
    if x.ndim == 1:
        return predict_one(state, x, cutoff, dense, conf)

    def on(cfg: LWPRConfig, store: RFStore):
        s = state._replace(config=dataclasses.replace(cfg, live_prefix=False), store=store)
        return jax.lax.map(functools.partial(predict_one, s, cutoff=cutoff, dense=dense,
                                             conf=conf), x)

    return on_live(state.config, state.store, on)


class Prediction(NamedTuple):
    """What every prediction returns (docs/algorithm.md §4); leaves of shape (..., n_out), raw units."""

    mean: jax.Array  #: ŷ = Σ w ŷ_k / Σ w over the trustworthy RFs with w > cutoff (0 if none).
    conf: jax.Array | None  #: confidence bound; None where it was not asked for.
    w_max: jax.Array  #: the largest activation of any RF of the output.


def predict(
    state: LWPRState,
    x: jax.Array,
    *,
    cutoff: float | jax.Array = 0.001,
    conf: bool = False,
    dense: bool = False,
) -> Prediction:
    """Predict at x (``lwpr_predict``, docs/algorithm.md §4); x of shape (n_in,) or batched (B, n_in).

    Args:
      state: the model.
      x: (n_in,) or (B, n_in) raw inputs. For many queries pass the batch: called eagerly, it
        runs in compiled blocks of ``BLOCK`` queries (fewer: the next power of two; the last
        block padded), so it compiles at most log₂(BLOCK) + 1 shapes whatever B, and each
        block maps its queries one after the other, in memory O(capacity). Do not
        ``jax.vmap`` the single-query call over a large batch: vmap evaluates every query's
        pass over all slots at once (10,000 queries × 9,000 slots asked for 59 GB).
      cutoff: RFs with w ≤ cutoff are ignored (C++ default 0.001; Python/Matlab use 0).
      conf: also compute the confidence bounds (docs/algorithm.md §4). Without them, a model with
        ``linear_cache`` predicts in one pass over the linear models of all K_max RFs.
      dense: always visit all K_max RFs on the PLS path (otherwise an active set of
        ``active_size`` RFs, with an automatic fallback to all RFs when more than that have
        w > cutoff).

    Returns:
      A :class:`Prediction`. Far from the data the mean is 0 and conf 1e20 (times norm_out),
      as in the reference.
    """
    cfg = state.config
    check_input_array("x", x)
    check_cutoff(cutoff)
    x = jnp.asarray(x)
    if x.shape[-1:] != (cfg.n_in,) or x.ndim not in (1, 2):
        raise ValueError(f"x must have shape ({cfg.n_in},) or (B, {cfg.n_in}), got {x.shape}")
    if x.ndim == 1 or x.shape[0] == 0 or grow.is_traced(state, x, cutoff):
        return Prediction(*_predict_batch(state, x, cutoff, dense, conf))
    B = x.shape[0]
    size = min(BLOCK, 1 << (B - 1).bit_length())  # a power of two up to BLOCK
    pad = -B % size
    xs = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad, cfg.n_in))]) if pad else x
    parts = [_predict_batch(state, xs[i : i + size], cutoff, dense, conf)
             for i in range(0, B + pad, size)]
    yp, cf, wm = (None if parts[0][k] is None else jnp.concatenate([p[k] for p in parts])[:B]
                  for k in range(3))
    return Prediction(yp, cf, wm)


@jax.jit
def predict_jacobian(
    state: LWPRState, x: jax.Array, *, cutoff: float | jax.Array = 0.001
) -> tuple[jax.Array, jax.Array]:
    """Prediction and its Jacobian ∂y/∂x by forward-mode autodiff (``lwpr_predict_J``, docs/algorithm.md §4).

    Autodiff of the prediction (over all RFs) gives exactly the formula of docs/algorithm.md §4
    ∂y/∂x = (Σ_k [w_k slope_k + ŷ_k ∂w_k/∂x] − ŷ Σ_k ∂w_k/∂x) / Σ w, ∂w/∂x = 2w'D(x̂ − c),
    scaled by norm_out / norm_in (the set of contributing RFs held fixed).

    Args:
      state: the model; x: (n_in,) raw input; cutoff: as in :func:`predict`.

    Returns:
      (yp, J): (n_out,) prediction and (n_out, n_in) Jacobian.
    """

    def f(xx: jax.Array) -> jax.Array:
        return predict_one(state, xx, cutoff, False, conf=False)[0]

    x = jnp.asarray(x, state.params.w_gen.dtype)
    return f(x), jax.jacfwd(f)(x)
