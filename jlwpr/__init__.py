"""jlwpr: Locally Weighted Projection Regression (LWPR) in pure JAX.

A faithful, functional re-implementation of the reference LWPR library (Klanke, Vijayakumar,
Schaal, JMLR 9, 2008; Vijayakumar, D'Souza, Schaal, Neural Computation 17, 2005) with static
shapes that grow with the model between compiled chunks, an exact candidate search for the
active set and vmappable hyperparameters. See ``docs/lwpr_notes.md`` and ``docs/growth.md``.
"""

from jlwpr._src.grow import at_limits, resize, run_growing
from jlwpr._src.io import FORMAT_VERSION, load, save
from jlwpr._src.metric import (
    LWPRRateState,
    dist_derivatives,
    reference_metric_optimizer,
    scale_by_lwpr_rate,
    scale_by_transient,
)
from jlwpr._src.parallel import fit_parallel, groups_for, merge_outputs, split_outputs
from jlwpr._src.params import LWPRConfig, LWPRParams, make_config, make_params
from jlwpr._src.predict import predict, predict_jacobian
from jlwpr._src.prior import PriorLearner, create_from_prior, prior_learner
from jlwpr._src.state import LWPRState, RFState, init, num_rfs
from jlwpr._src.update import add_rf, fit, update

__all__ = [
    "FORMAT_VERSION",
    "LWPRConfig",
    "LWPRParams",
    "LWPRRateState",
    "LWPRState",
    "PriorLearner",
    "RFState",
    "add_rf",
    "at_limits",
    "create_from_prior",
    "dist_derivatives",
    "fit",
    "fit_parallel",
    "groups_for",
    "init",
    "load",
    "make_config",
    "make_params",
    "merge_outputs",
    "num_rfs",
    "predict",
    "predict_jacobian",
    "prior_learner",
    "reference_metric_optimizer",
    "resize",
    "run_growing",
    "save",
    "scale_by_lwpr_rate",
    "scale_by_transient",
    "split_outputs",
    "update",
]
