"""Execute notebooks/sarcos.ipynb (kernel python3) on the SARCOS file; skipped without the file.

The file is read from ``$JLWPR_SARCOS`` or ``../shared/data/sarcos/sarcos_inv_test.mat`` beside
the repository, as the notebook does (``docs/data.md``: where to get it). Two passes over 3,559 rows with seven outputs take about
1.5-2 minutes on 2 CPU cores (mostly compiling), hence the integration marker (run with
``-m integration``).
"""

import os

import pytest

from tests.notebook_run import ROOT, run_notebook

pytest.importorskip("scipy")

DATA = os.environ.get(
    "JLWPR_SARCOS", os.path.join(ROOT, "..", "shared", "data", "sarcos", "sarcos_inv_test.mat")
)


@pytest.mark.integration
def test_sarcos_notebook_executes():
    if not os.path.isfile(DATA):
        pytest.skip(f"SARCOS file not found at {DATA}; set JLWPR_SARCOS")
    outputs = run_notebook("sarcos.ipynb", timeout=600)
    assert "test nMSE per joint" in outputs
    assert "RFs per output" in outputs
