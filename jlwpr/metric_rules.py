"""The distance metric's update rules as optax gradient transformations (docs/algorithm.md §3.2c).

- ``reference_metric_optimizer(...)``: the reference's rule, the transient scaling and the
  learning-rate rule chained.
- ``scale_by_transient(...)``: the reference's ΔM safety scaling.
- ``scale_by_lwpr_rate(init_alpha, meta=..., meta_rate=...)``: the per-element learning rates,
  with IDBD meta-learning; its state is ``LWPRRateState(alpha, b, h)``.
- ``METRIC_OPTIMIZERS``: the names `jlwpr.init(..., metric_optimizer=NAME)` accepts (the
  reference's rule or an optax optimizer run at the rate ``metric_rate``).
"""

from jlwpr._src.config import METRIC_OPTIMIZERS
from jlwpr._src.metric_rules import (
    LWPRRateState,
    reference_metric_optimizer,
    scale_by_lwpr_rate,
    scale_by_transient,
)

__all__ = [
    "LWPRRateState",
    "METRIC_OPTIMIZERS",
    "reference_metric_optimizer",
    "scale_by_lwpr_rate",
    "scale_by_transient",
]
