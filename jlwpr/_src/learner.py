"""One learner type: LWPR as a tuple of pure functions over an `LWPRState` (cf. optax).

``jlwpr.lwpr(n_in, n_out, **options)`` and ``jlwpr.with_prior(learner, prior, mode=...)`` both
return a :class:`Learner`; every function but ``init`` takes the state first and returns
``(state, out)``. The state carries the hyperparameters as traced leaves (``state.params``),
so learners that differ only in them share one compilation, and ``jax.vmap`` over states
sweeps them.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax

from .params import DEFAULTS, LWPRParams
from .predict import Prediction, predict
from .state import LWPRState, init
from .update import fit, update


class Learner(NamedTuple):
    """LWPR, with or without a prior, as pure functions.

    - ``init(params=None) -> state``: an empty model (``params``: ready-made, e.g. traced
      :class:`LWPRParams` under ``vmap``; default the factory's hyperparameters).
    - ``update(state, x, y) -> (state, yp)``: one sample (docs/algorithm.md §3); yp is the a-posteriori
      prediction.
    - ``fit(state, X, Y, *, chunk=1024) -> (state, Yp)``: ``update`` over a stream, in compiled
      chunks between which the model grows (``docs/growth.md``).
    - ``predict(state, x, *, cutoff=..., conf=False) -> (state, Prediction)``: the prediction
      at x (docs/algorithm.md §4). The plain learner returns the state unchanged; with a prior in
      ``"taylor"`` mode a query far from every RF creates one (paper eq. 8).

    Called eagerly the functions grow the model when it needs room; inside ``jit``/``vmap``
    the model keeps its sizes (`jlwpr.growth.at_limits` allocates its ceilings first).
    """

    init: Callable[..., LWPRState]
    update: Callable[..., tuple[LWPRState, jax.Array]]
    fit: Callable[..., tuple[LWPRState, jax.Array]]
    predict: Callable[..., tuple[LWPRState, Prediction]]


def lwpr(n_in: int, n_out: int = 1, **options: Any) -> Learner:
    """Plain LWPR (the reference algorithm, docs/algorithm.md §3-§4) as a :class:`Learner`.

    Args:
      n_in: input dimension N.
      n_out: number of outputs.
      **options: the keywords of `jlwpr.init`: size ceilings, switches, ``dtype`` and the
        hyperparameters of docs/algorithm.md §2. They are validated here, before anything is traced.

    Returns:
      The learner; ``learner.init()`` is ``jlwpr.init(n_in, n_out, **options)``, and
      ``update``, ``fit`` are `jlwpr.update`, `jlwpr.fit`.
    """
    empty = init(n_in, n_out, **options)  # validated now; states are immutable, so reused
    switches = {k: v for k, v in options.items() if k not in DEFAULTS}

    def init_fn(params: LWPRParams | None = None) -> LWPRState:
        if params is None:
            return empty
        return init(n_in, n_out, params=params, **switches)

    def predict_fn(state: LWPRState, x: Any, **kw: Any) -> tuple[LWPRState, Prediction]:
        return state, predict(state, x, **kw)

    return Learner(init=init_fn, update=update, fit=fit, predict=predict_fn)
