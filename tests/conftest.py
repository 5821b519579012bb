"""Test configuration: float64 (the dynamics oracles need it), the recommended XLA CPU flags,
JAX's persistent compilation cache, and the fixtures shared by the packages' tests.

The tests compile many small models, whose whole ``lax.scan`` falls under the recommended
small-loop threshold and would compile as one function (the suite took 14.5 instead of 9
minutes); they keep XLA's default threshold. `tests/dynamics/test_runtime.py` checks that the
threshold changes no result.

Most of the suite's time is compilation, the same from run to run: the compiled programs are kept
on disk (``$JAX_COMPILATION_CACHE_DIR``, default ``~/.cache/jlwpr/jax-tests``) and read back by
the next run. The variables are set in the environment before JAX starts, so the fresh
interpreters and notebook kernels that some tests start use the same cache.
"""

import os

os.environ.setdefault(
    "JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "jlwpr", "jax-tests")
)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.05")

import jax  # noqa: E402
import pytest  # noqa: E402

import dynamics  # noqa: E402
from dynamics.runtime import configure  # noqa: E402

jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
jax.config.update(
    "jax_persistent_cache_min_compile_time_secs",
    float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]),
)
configure(small_loop_bytes=None)


@pytest.fixture(scope="session")
def robot():
    """The Puma 560 of `dynamics` (an immutable pytree, shared by every test)."""
    return dynamics.puma560()
