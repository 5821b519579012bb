"""Run Python code in a fresh interpreter: for tests that need their own XLA flags (host devices,
the small-while-loop threshold), which XLA reads only once per process."""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_python(code: str, *args: str, xla_flags: str | None = None, timeout: float = 900) -> str:
    """Run ``code`` with the repository importable and ``XLA_FLAGS`` set to ``xla_flags`` (unset
    if None); assert it succeeds and return the last line of its standard output."""
    env = dict(os.environ, PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("XLA_FLAGS", None)
    if xla_flags is not None:
        env["XLA_FLAGS"] = xla_flags
    p = subprocess.run([sys.executable, "-c", code, *args], env=env, cwd=ROOT,
                       capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, p.stderr[-3000:]
    return p.stdout.strip().splitlines()[-1]
