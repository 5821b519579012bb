"""The active set's selection (`masks.first_n`, `active.select_active`) against numpy's
``flatnonzero`` on masks of every size class: fewer slots than a block, sizes that are not a
multiple of it, more set entries than asked for and none at all."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from jlwpr._src import active, masks

SHAPES = [(1, 1), (1, 5), (3, 32), (2, 33), (6, 512), (7, 2050)]


def first_n_oracle(mask: np.ndarray, n: int) -> np.ndarray:
    out = np.full((mask.shape[0], n), -1)
    for o, row in enumerate(mask):
        hit = np.flatnonzero(row)[:n]
        out[o, : len(hit)] = hit
    return out


def select_oracle(row: np.ndarray, size: int, thresh: float) -> list[int]:
    """numpy's first maximum, the first maximum without it, then the others above thresh."""
    i_max = int(np.argmax(row))
    rest = row.copy()
    rest[i_max] = -np.inf
    i_sec = int(np.argmax(rest))
    others = [k for k in np.flatnonzero(row > thresh) if k not in (i_max, i_sec)]
    return ([i_max, i_sec] + others + [-1] * size)[:size]


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("density", [0.0, 0.03, 0.5, 1.0])
def test_first_n_equals_flatnonzero(shape, density):
    rng = np.random.default_rng(shape[1])
    mask = rng.uniform(size=shape) < density
    for n in (1, 3, 40):
        got = np.asarray(masks.first_n(jnp.asarray(mask), n))
        np.testing.assert_array_equal(got, first_n_oracle(mask, n))


@pytest.mark.parametrize("shape", [s for s in SHAPES if s[1] >= 2])
def test_select_active_two_most_active_then_the_others_in_slot_order(shape):
    rng = np.random.default_rng(7)
    # ties included: activations on a coarse grid, most of them zero
    w = np.round(rng.uniform(size=shape) * (rng.uniform(size=shape) < 0.1), 1)
    thresh = 0.05
    for size in (2, 8, 32):
        idx, n_above = (np.asarray(a) for a in active.select_active(jnp.asarray(w), size, thresh))
        for o, row in enumerate(w):
            np.testing.assert_array_equal(idx[o], select_oracle(row, size, thresh))
            assert n_above[o] == np.sum(row > thresh)


@pytest.mark.parametrize("shape", [(3, 2), (2, 33), (4, 100)])
@pytest.mark.parametrize("live", [0, 1, 2, 5])
@pytest.mark.parametrize("low", [np.finfo(np.float64).min, -np.inf])
def test_select_active_among_empty_slots(shape, live, low):
    """Empty slots score the least float (as `find_active` gives them) or -inf: with fewer
    than two live slots the first empty ones fill the first two entries (numpy's argmax), and
    the padding of the last block of 32 never comes first."""
    rng = np.random.default_rng(live)
    w = np.full(shape, low)
    for o in range(shape[0]):
        at = rng.choice(shape[1], size=min(live, shape[1]), replace=False)
        w[o, at] = -rng.uniform(0, 20, size=len(at))
    idx, n_above = (np.asarray(a) for a in active.select_active(jnp.asarray(w), 4, -13.8))
    for o, row in enumerate(w):
        np.testing.assert_array_equal(idx[o], select_oracle(row, 4, -13.8))
        assert n_above[o] == np.sum(row > -13.8)
