"""Execute notebooks/sarcos.ipynb (kernel python3) on the SARCOS file; skipped without the file.

The file is read from ``$JLWPR_SARCOS`` or ``../shared/data/sarcos/sarcos_inv_test.mat`` beside
the repository, as the notebook does. Two passes over 3,559 rows with seven outputs take about
1.5-2 minutes on 2 CPU cores (mostly compiling), hence the integration marker (run with
``-m integration``).
"""

import os

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("scipy")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DATA = os.environ.get(
    "JLWPR_SARCOS", os.path.join(ROOT, "..", "shared", "data", "sarcos", "sarcos_inv_test.mat")
)


@pytest.mark.integration
def test_sarcos_notebook_executes():
    if not os.path.isfile(DATA):
        pytest.skip(f"SARCOS file not found at {DATA}; set JLWPR_SARCOS")
    path = os.path.join(ROOT, "notebooks", "sarcos.ipynb")
    nb = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(
        nb,
        timeout=600,
        kernel_name="python3",
        resources={"metadata": {"path": os.path.dirname(path)}},
    )
    client.execute()
    outputs = "".join(
        o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
    )
    assert "test nMSE per joint" in outputs
    assert "RFs per output" in outputs
    # The notebook ran to its end: the last code cell drew the torque figure.
    assert any(o.get("output_type") == "display_data" for o in nb.cells[-2].get("outputs", []))
