"""Execute notebooks/lwpr_basics.ipynb (kernel python3) and check it runs without errors."""

import pytest

from tests.notebook_run import run_notebook


@pytest.mark.integration
def test_lwpr_basics_notebook_executes():
    assert "#RFs" in run_notebook("lwpr_basics.ipynb", timeout=300)
