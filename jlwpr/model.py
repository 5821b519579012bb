"""The parts of a model below the learner's functions, for code that builds or edits models.

- ``LWPRConfig`` / ``make_config(n_in, n_out, **fields)``: the static shapes and switches of a
  model (a static pytree node; changing one recompiles), validated.
- ``RFState``: the record of one receptive field (``state.rfs`` unpacks the store into it).
- ``add_rf(state, x, value, slope=None, *, output=0)``: one RF created at x holding a given
  local model (docs/algorithm.md §3.3, §9).
- ``create_from_prior(state, x, prior, ...)``: the prior learner's creation step (paper eq. 8):
  RFs at x holding the prior's first-order Taylor model where no RF is active.
- ``FORMAT_VERSION``: the version `jlwpr.save` writes.
"""

from jlwpr._src.config import LWPRConfig, make_config
from jlwpr._src.io import FORMAT_VERSION
from jlwpr._src.prior import create_from_prior
from jlwpr._src.rf import RFState
from jlwpr._src.update import add_rf

__all__ = ["FORMAT_VERSION", "LWPRConfig", "RFState", "add_rf", "create_from_prior", "make_config"]
