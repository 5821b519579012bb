"""Tests of the experiment package."""

#: The learner of the defaults before 2026-12-17 (`sweeps.settings`), which the tests whose
#: figures were measured with it pin.
FORMER_LWPR = {"init_D": [2.0, 50.0, 0.5], "w_gen": 0.1}
