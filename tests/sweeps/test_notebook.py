"""Execute notebooks/sweeps.ipynb (kernel python3): a small sweep, its heatmaps, the best config."""

import os

import pytest

from tests.notebook_run import run_notebook


@pytest.mark.integration
def test_sweeps_notebook_executes(tmp_path):
    outputs = run_notebook("sweeps.ipynb", timeout=900, cwd=str(tmp_path))
    assert "best score" in outputs and '"lwpr"' in outputs
    assert os.path.exists(tmp_path / "results" / "sweep_notebook" / "best_config.json")
