"""Sizes that follow the live model, for code that runs the learner's compiled chunks itself.

`jlwpr.fit`, `jlwpr.update` and the prior learner grow a model between compiled chunks on their
own (``docs/growth.md``). These are the pieces they are made of, for a caller that runs its own
traced program over a model (a closed loop, a sweep) and grows it between programs:

- ``resize(state, *, capacity, max_reg, active_size, search_size, active_block)``: the same
  model with larger arrays (new slots empty, new PLS directions zero; nothing computed changes).
- ``at_limits(state)``: the model resized to its ceilings, where a traced program computes what
  the eager, growing call computes.
- ``run_growing(run, carry, get, put)``: ``run(carry)`` (one compiled chunk) rerun on a resized
  model until it fits, so the result is that of a model at its ceilings.
"""

from jlwpr._src.grow import at_limits, resize, run_growing

__all__ = ["at_limits", "resize", "run_growing"]
