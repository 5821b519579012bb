"""jlwpr held to the reference C library sample by sample (issue 36, item 5).

``../shared/data/lwpr_reference/`` (beside the repository; its README.md) holds what the
reference library (ipab-slmc/lwpr 4252d69, float64) returned on three public streams: the
a-posteriori prediction ``yp`` that ``lwpr_update`` wrote for every sample, the RFs per output
after every sample, the final model's predictions ``pred_q`` at ``Q`` (cutoff 0.001) and its mean
PLS directions per RF. Each case builds the model with exactly the file's settings (every other
hyperparameter is the library's default, which is jlwpr's too), with the C library's pruning
rule (``prune="wider"``; docs/algorithm.md §10 D1), runs one `jlwpr.fit` over the stream in
float64 and asserts:

- the RFs per output after EVERY sample equal the reference's. `fit` returns the final model
  only, so the count after sample t is rebuilt from it: an RF's centre is the normalised input of
  the sample that created it and never moves, and nothing is pruned (w_prune = 1 never fires with
  a Gaussian kernel; ``n_pruned == 0`` is asserted, as is that every centre is exactly one
  sample's input), so the count after t is the number of centres created at samples ≤ t. The
  reference's own counts never fall and rise by at most one per sample;
- ``yp`` after every sample within ``atol + rtol·|yp_ref|``, rtol = 1e-9, atol = 1e-9·std(y)
  per output; the same for the final predictions at ``Q``;
- the mean PLS directions per RF equal the reference's (sums of integers: exactly).

Measured (2 CPU cores, float64), largest deviation over all samples, per output, in units of
std(y) (relative to |yp_ref|):

- cross_diag: yp 2.1e-14 (rel 3.8e-11), pred_q 2.3e-14; RF counts and nReg equal;
- cross_full_meta: yp 1.9e-14 (rel 1.2e-10), pred_q 1.3e-14; RF counts and nReg equal;
- puma6: yp 5.5e-13 .. 3.1e-11 (rel 4.4e-11 .. 1.5e-8), pred_q 5.2e-14 .. 7.0e-12; RF counts
  and nReg equal

(the largest relative deviations, here and at ``Q`` (puma6 up to 1.9e-9), are at values near
0, which the atol covers). The
deviations are float64 rounding accumulated over 12,000-20,000 dependent updates (they grow with
the sample index: puma6 stays below 1.3e-13·std over its first 1,000 samples). A rule that
differed from the reference moves ``yp`` far beyond the tolerance, which leaves a margin of 30
(puma6) to 5e4 (cross) over the measurement: init_alpha 0.1 % off on cross_diag keeps every RF
count but moves ``yp`` by 3e-3·std. On cross_diag ``prune="narrower"`` gives the same numbers
(nothing is pruned, so the rule is never used). Time per stream (the fixture's `fit`, mostly compiling; 2 shared CPU cores):
cross_diag 30 s cold, 16 s with the test suite's compilation cache warm; cross_full_meta 45 s,
14 s; puma6 140-200 s, hence marked slow (``-m slow``). The two cross streams run by default.

Skipped, with the reason, where the folder or a file is absent (users do not have ../shared).
"""

from __future__ import annotations

from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

import jlwpr

REF_DIR = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "lwpr_reference"

RTOL = 1e-9  #: relative tolerance of yp and pred_q
ATOL_STD = 1e-9  #: absolute tolerance of yp and pred_q, in units of the output's std

STREAMS = [
    "cross_diag",
    "cross_full_meta",
    pytest.param("puma6", marks=pytest.mark.slow),  # ~200 s, 18-D inputs, 6 outputs
]


def load(name: str) -> dict[str, np.ndarray]:
    """The arrays of ``<REF_DIR>/<name>.npz``, or skip with the reason."""
    if not REF_DIR.is_dir():
        pytest.skip(f"reference traces not found: no folder {REF_DIR}")
    path = REF_DIR / f"{name}.npz"
    if not path.is_file():
        pytest.skip(f"reference trace not found: {path}")
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


@pytest.fixture(scope="module", params=STREAMS)
def traced(request):
    """(reference arrays, final jlwpr model, its a-posteriori predictions) of one stream."""
    ref = load(request.param)
    X, Y = ref["X"], ref["Y"]
    s = jlwpr.init(
        X.shape[1],
        Y.shape[1],
        dtype=jnp.float64,
        prune="wider",  # the C library's rule (never fires here: w_prune = 1)
        init_D=float(ref["init_D"]),
        init_alpha=float(ref["init_alpha"]),
        w_gen=float(ref["w_gen"]),
        diag_only=bool(ref["diag_only"]),
        meta=bool(ref["meta"]),
        meta_rate=float(ref["meta_rate"]),
        norm_in=ref["norm_in"],
        norm_out=ref["norm_out"],
    )
    s, Yp = jlwpr.fit(s, X, Y)
    return ref, s, np.asarray(Yp)


def counts_per_sample(ref: dict[str, np.ndarray], s) -> np.ndarray:
    """(T, n_out) RFs per output after each sample, rebuilt from the final model's centres."""
    Xn = ref["X"] / ref["norm_in"]
    T = Xn.shape[0]
    active, centres = np.asarray(s.rfs.active), np.asarray(s.rfs.c)
    out = np.zeros((T, active.shape[0]), np.int64)
    for o in range(active.shape[0]):
        births = []
        for c in centres[o][active[o]]:
            hit = np.flatnonzero(np.all(Xn == c, axis=1))
            assert len(hit) == 1, f"output {o}: a centre {c} is not exactly one sample's input"
            births.append(hit[0])
        out[:, o] = np.searchsorted(np.sort(births), np.arange(T), side="right")
    return out


def assert_close(got: np.ndarray, want: np.ndarray, std: np.ndarray, what: str) -> None:
    dev = np.abs(got - want)
    bad = dev > ATOL_STD * std + RTOL * np.abs(want)
    if bad.any():
        i, o = np.argwhere(bad)[0]
        raise AssertionError(
            f"{what}: first deviation beyond tolerance at row {i}, output {o}: jlwpr "
            f"{got[i, o]!r}, reference {want[i, o]!r}; largest |Δ|/std per output "
            f"{(dev / std).max(0)}"
        )


def test_no_rf_pruned_refused_or_lost(traced):
    """The conditions of the per-sample count: nothing pruned, refused, rejected or skipped."""
    ref, s, _ = traced
    assert int(s.n_skipped) == 0 and int(s.n_data) == ref["X"].shape[0]
    for name in ("n_pruned", "n_refused", "n_rejected", "n_saturated", "n_capped"):
        assert np.all(np.asarray(getattr(s, name)) == 0), name
    d = np.diff(ref["n_rfs"], axis=0)
    assert d.min() >= 0 and d.max() <= 1  # the reference too never prunes


def test_rf_count_after_every_sample(traced):
    ref, s, _ = traced
    got, want = counts_per_sample(ref, s), ref["n_rfs"]
    np.testing.assert_array_equal(np.asarray(jlwpr.num_rfs(s)), want[-1])
    diff = np.flatnonzero(np.any(got != want, axis=1))
    assert diff.size == 0, (
        f"RF counts first differ after sample {diff[0]}: jlwpr {got[diff[0]]}, "
        f"reference {want[diff[0]]} ({diff.size} samples differ)"
    )


def test_a_posteriori_prediction_every_sample(traced):
    ref, _, Yp = traced
    assert_close(Yp, ref["yp"], ref["Y"].std(0), "yp")


def test_final_predictions(traced):
    ref, s, _ = traced
    p = np.asarray(jlwpr.predict(s, ref["Q"], cutoff=float(ref["cutoff"])).mean)
    assert_close(p, ref["pred_q"], ref["Y"].std(0), "pred_q")


def test_mean_pls_directions(traced):
    ref, s, _ = traced
    active, n_reg = np.asarray(s.rfs.active), np.asarray(s.rfs.n_reg)
    n = active.sum(1)
    total = np.where(active, n_reg, 0).sum(1)
    np.testing.assert_array_equal(total, np.rint(ref["mean_nreg"] * n).astype(int))
    np.testing.assert_allclose(total / n, ref["mean_nreg"], rtol=1e-12)
