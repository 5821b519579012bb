"""jlwpr: Locally Weighted Projection Regression (LWPR) in pure JAX.

A faithful, functional re-implementation of the reference LWPR library (Klanke, Vijayakumar,
Schaal, JMLR 9, 2008; Vijayakumar, D'Souza, Schaal, Neural Computation 17, 2005) with static
shapes that grow with the model between compiled chunks, an exact search for the active set
(a box index over the slots) and vmappable hyperparameters. ``jlwpr.lwpr(n_in, n_out,
**options)`` and ``jlwpr.with_prior(learner, prior)`` return a `Learner` of pure functions;
`init`, `update`, `fit` and `predict` are its plain functions at module level. The machinery
lives in submodules: `jlwpr.growth` (sizes that follow the model), `jlwpr.parallel` (outputs
over devices), `jlwpr.metric_rules` (the metric's optax rules) and `jlwpr.model` (the static
config, the RF record, writing one RF). See ``docs/lwpr_notes.md`` and ``docs/growth.md``.
"""

from jlwpr import growth, metric_rules, model, parallel
from jlwpr._src.io import load, save
from jlwpr._src.learner import Learner, lwpr
from jlwpr._src.params import LWPRParams, make_params
from jlwpr._src.predict import Prediction, predict, predict_jacobian
from jlwpr._src.prior import with_prior
from jlwpr._src.state import LWPRState, init, num_rfs
from jlwpr._src.update import fit, update

__all__ = [
    "LWPRParams",
    "LWPRState",
    "Learner",
    "Prediction",
    "fit",
    "growth",
    "init",
    "load",
    "lwpr",
    "make_params",
    "metric_rules",
    "model",
    "num_rfs",
    "parallel",
    "predict",
    "predict_jacobian",
    "save",
    "update",
    "with_prior",
]
