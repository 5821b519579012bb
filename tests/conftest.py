"""Test configuration: float64 (the dynamics oracles need it) and the recommended XLA CPU flags."""

from dynamics.runtime import configure

configure()
