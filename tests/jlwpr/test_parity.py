"""Parity of jlwpr with the reference figures of docs/algorithm.md §7 (cross function A and C,
the 1-D case): summary figures over seeds, where no per-sample trace of the reference exists.
Config B (diagonal metric, no meta) is held to the reference sample by sample instead
(`tests/jlwpr/test_reference_trace.py`, stream ``cross_diag``)."""

import functools

import jax.numpy as jnp
import numpy as np
import pytest

import jlwpr
from tests.jlwpr.datasets import (
    REFERENCE,
    cross_grid,
    fit_seeds,
    nmse,
    onedim_data,
    onedim_f,
    unstack,
)

SEEDS = range(5)


@functools.cache
def _fitted(config: str):
    """The stacked final states of config ``config`` over `SEEDS` (fitted once per module)."""
    return fit_seeds(config, SEEDS)


@pytest.fixture(scope="module", params=["A", "C"])
def fitted(request):
    config = request.param
    return config, _fitted(config)


def test_cross_parity(fitted):
    """nMSE within the reference's mean + 3 sd, mean RF count within ±25 % (5 seeds)."""
    config, S = fitted
    G, YT = cross_grid()
    m, sd, nrf, _ = REFERENCE[config]
    errs, counts = [], []
    for i in SEEDS:
        s = unstack(S, i)
        p = np.asarray(jlwpr.predict(s, G, cutoff=0.001).mean)[:, 0]
        errs.append(nmse(YT, p))
        counts.append(int(jlwpr.num_rfs(s)[0]))
        assert int(s.n_refused[0]) == 0 and int(s.n_skipped) == 0
    print(config, "nMSE", np.mean(errs), np.std(errs), "RFs", np.mean(counts), np.std(counts))
    assert np.mean(errs) <= m + 3 * sd
    assert max(errs) <= m + 5 * sd
    assert abs(np.mean(counts) - nrf) <= 0.25 * nrf
    # docs/algorithm.md §7: every RF ends with nReg = 2 (the maximum for N = 2)
    s = unstack(S, 0)
    assert np.all(np.asarray(s.rfs.n_reg)[np.asarray(s.rfs.active)] == 2)


def test_cross_confidence_coverage():
    """Config C: ≥ 95 % of grid points have |error| ≤ conf; median conf ≈ 0.13 (docs/algorithm.md §7)."""
    S = _fitted("C")
    G, YT = cross_grid()
    for i in SEEDS:
        p, c, _ = jlwpr.predict(unstack(S, i), G, conf=True)
        p, c = np.asarray(p)[:, 0], np.asarray(c)[:, 0]
        assert np.mean(np.abs(YT - p) <= c) >= 0.95
        assert 0.09 <= np.median(c) <= 0.18


def test_far_from_data_is_zero_with_huge_conf():
    """Far from any RF the prediction is exactly 0 with conf = 1e20 (docs/algorithm.md §5.6)."""
    s = unstack(_fitted("C"), 0)
    p, c, _ = jlwpr.predict(s, jnp.array([50.0, -50.0]), conf=True)
    assert float(p[0]) == 0.0 and float(c[0]) == 1e20


def test_onedim_parity():
    """matlab/test_lwpr_1D.m: nMSE in the reference range, ≈21 RFs, calibrated conf (docs/algorithm.md §7)."""
    xt = np.linspace(0, 10, 500)
    yt = 5 + onedim_f(xt)
    errs, counts, ratios = [], [], []
    for seed in range(3):
        X, Y = onedim_data(seed)
        s = jlwpr.init(
            1, 1, init_D=20.0, penalty=1e-4, init_alpha=40.0, capacity_limit=64, active_limit=16
        )
        s, _ = jlwpr.fit(s, X, Y)
        p, c, _ = jlwpr.predict(s, xt[:, None], conf=True, cutoff=0.0)
        errs.append(nmse(yt, np.asarray(p)[:, 0]))
        counts.append(int(jlwpr.num_rfs(s)[0]))
        ratios.append(np.median(np.asarray(c)[1:, 0] / (0.1 * xt[1:])))
    print("1-D nMSE", errs, "RFs", counts, "conf ratio", ratios)
    assert np.mean(errs) <= 0.026 and max(errs) <= 0.04
    assert all(abs(n - 21) <= 0.25 * 21 for n in counts)
    assert 0.75 <= np.mean(ratios) <= 1.4
