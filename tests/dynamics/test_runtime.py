"""`dynamics.runtime`: the recommended XLA flags, added without overriding the user's, change
the speed and not the results; ``threads`` sizes XLA's intra-op thread pool; the command lines'
persistent compilation cache."""

import json
import os

import numpy as np
import pytest

from dynamics.runtime import (
    SMALL_LOOP_BYTES,
    compilation_cache_dir,
    configure,
    recommended_cpu_flags,
    with_cpu_flags,
)
from tests.subprocess_run import run_python

EXTRA = "--xla_backend_extra_options"
KEY = "xla_cpu_small_while_loop_byte_threshold"


def test_adds_every_flag_to_empty_flags():
    assert with_cpu_flags("").split() == list(recommended_cpu_flags())
    assert f"{EXTRA}={KEY}={SMALL_LOOP_BYTES}" in recommended_cpu_flags()
    assert not any(f.startswith(EXTRA) for f in recommended_cpu_flags(None))


def test_keeps_the_users_values():
    user = f"--xla_cpu_use_fusion_emitters=true {EXTRA}={KEY}=5"
    assert with_cpu_flags(user) == user


def test_merges_into_the_users_extra_options():
    out = with_cpu_flags(f"--xla_force_host_platform_device_count=2 {EXTRA}=a=1").split()
    assert out[0] == "--xla_force_host_platform_device_count=2"
    assert f"{EXTRA}=a=1,{KEY}={SMALL_LOOP_BYTES}" in out
    assert sum(f.startswith(EXTRA) for f in out) == 1
    assert with_cpu_flags(" ".join(out)) == " ".join(out)


RUN = (
    "import json, sys\n"
    "from dynamics.runtime import configure; configure(small_loop_bytes=int(sys.argv[1]) or None)\n"
    "import jax, jax.numpy as jnp, numpy as np, jlwpr\n"
    "rng = np.random.default_rng(0)\n"
    "X = jnp.asarray(rng.uniform(-1, 1, (400, 4)))\n"
    "Y = jnp.stack([jnp.sin(3 * X[:, 0]) * X[:, 1], jnp.cos(2 * X[:, 2]) + X[:, 3]], 1)\n"
    "s, Yp = jlwpr.fit(jlwpr.init(4, 2, capacity_limit=32, active_limit=8, init_D=4.0), X, Y)\n"
    "print(json.dumps(dict(Yp=np.asarray(Yp).tolist(), n=np.asarray(jlwpr.num_rfs(s)).tolist())))\n"
)


def _run(small_loop_bytes):
    return json.loads(run_python(RUN, str(small_loop_bytes)))


@pytest.mark.integration
def test_small_loop_threshold_changes_no_result():
    hoisted, default = _run(SMALL_LOOP_BYTES), _run(0)
    assert hoisted["n"] == default["n"] and min(default["n"]) > 2
    np.testing.assert_allclose(hoisted["Yp"], default["Yp"], rtol=1e-13, atol=1e-13)


THREADS = (
    "import os, sys\n"
    "os.environ.pop('NPROC', None)\n"
    "if sys.argv[1] != '-':\n"
    "    os.environ['NPROC'] = sys.argv[1]\n"
    "from dynamics.runtime import configure; configure(threads=int(sys.argv[2]))\n"
    "import jax.numpy as jnp\n"
    "jnp.ones(1000).sum().block_until_ready()\n"
    "print(os.environ['NPROC'], len(os.listdir('/proc/self/task')))\n"
)


@pytest.mark.integration
def test_threads_size_the_intra_op_pool_unless_the_user_did():
    def run(preset, threads):
        nproc, n_threads = run_python(THREADS, preset, str(threads)).split()
        return nproc, int(n_threads)

    one, three = run("-", 1), run("-", 3)
    assert one[0] == "1" and three[0] == "3"
    assert three[1] >= one[1] + 2  # the pool's threads (/proc/self/task, Linux)
    assert run("3", 1)[0] == "3"
    with pytest.raises(ValueError, match="threads"):
        configure(threads=0)


CACHE = (
    "import os, sys\n"
    "from dynamics.runtime import configure\n"
    "configure(compilation_cache=sys.argv[1])\n"
    "import jax, jax.numpy as jnp\n"
    "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0)\n"
    "jax.jit(lambda x: jnp.sin(x) * 3.0 + x)(jnp.ones(7)).block_until_ready()\n"
    "print('done')\n"
)


@pytest.mark.integration
def test_compilation_cache_keeps_programs_unless_switched_off(tmp_path, monkeypatch):
    """A process configured with a cache folder writes its compiled programs there; with
    ``JLWPR_NO_COMPILATION_CACHE`` it writes nothing; the default folder follows JAX's variable."""
    on, off = tmp_path / "on", tmp_path / "off"
    run_python(CACHE, str(on))
    assert any(on.iterdir())
    monkeypatch.setenv("JLWPR_NO_COMPILATION_CACHE", "1")
    run_python(CACHE, str(off))
    assert not off.exists() or not any(off.iterdir())
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(on))
    assert compilation_cache_dir() == str(on)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR")
    assert compilation_cache_dir().endswith(os.path.join(".cache", "jlwpr", "jax"))
