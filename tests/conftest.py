"""Test configuration: float64 (the dynamics oracles need it) and the recommended XLA CPU flags,
and the fixtures shared by the packages' tests.

The tests compile many small models, whose whole ``lax.scan`` falls under the recommended
small-loop threshold and would compile as one function (the suite took 14.5 instead of 9
minutes); they keep XLA's default threshold. `tests/dynamics/test_runtime.py` checks that the
threshold changes no result.
"""

import pytest

import dynamics
from dynamics.runtime import configure

configure(small_loop_bytes=None)


@pytest.fixture(scope="session")
def robot():
    """The Puma 560 of `dynamics` (an immutable pytree, shared by every test)."""
    return dynamics.puma560()
