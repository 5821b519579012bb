"""jlwpr: Locally Weighted Projection Regression (LWPR) in pure JAX.

A faithful, functional re-implementation of the reference LWPR library (Klanke, Vijayakumar,
Schaal, JMLR 9, 2008; Vijayakumar, D'Souza, Schaal, Neural Computation 17, 2005) with static
shapes that grow with the model between compiled chunks, an exact search for the active set
(a box index over the slots) and vmappable hyperparameters. ``jlwpr.lwpr(n_in, n_out,
**options)`` and ``jlwpr.with_prior(learner, prior)`` return a `Learner` of pure functions;
`init`, `update`, `fit` and `predict` are its plain functions at module level. See
``docs/lwpr_notes.md`` and ``docs/growth.md``.
"""

from jlwpr._src.grow import at_limits, resize, run_growing
from jlwpr._src.io import FORMAT_VERSION, load, save
from jlwpr._src.learner import Learner, lwpr
from jlwpr._src.metric_rules import (
    LWPRRateState,
    reference_metric_optimizer,
    scale_by_lwpr_rate,
    scale_by_transient,
)
from jlwpr._src.parallel import fit_parallel, groups_for, merge_outputs, split_outputs
from jlwpr._src.params import METRIC_OPTIMIZERS, LWPRConfig, LWPRParams, make_config, make_params
from jlwpr._src.predict import Prediction, predict, predict_jacobian
from jlwpr._src.prior import create_from_prior, with_prior
from jlwpr._src.rf import RFState
from jlwpr._src.state import LWPRState, init, num_rfs
from jlwpr._src.update import add_rf, fit, update

__all__ = [
    "FORMAT_VERSION",
    "LWPRConfig",
    "LWPRParams",
    "LWPRRateState",
    "LWPRState",
    "Learner",
    "METRIC_OPTIMIZERS",
    "Prediction",
    "RFState",
    "add_rf",
    "at_limits",
    "create_from_prior",
    "fit",
    "fit_parallel",
    "groups_for",
    "init",
    "load",
    "lwpr",
    "make_config",
    "make_params",
    "merge_outputs",
    "num_rfs",
    "predict",
    "predict_jacobian",
    "reference_metric_optimizer",
    "resize",
    "run_growing",
    "save",
    "scale_by_lwpr_rate",
    "scale_by_transient",
    "split_outputs",
    "update",
    "with_prior",
]
