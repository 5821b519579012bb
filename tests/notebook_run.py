"""Run a notebook of ``notebooks/`` in a fresh kernel (python3) and return its printed text."""

import os

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_notebook(name: str, *, timeout: float, cwd: str | None = None) -> str:
    """Execute ``notebooks/<name>`` with ``cwd`` as its working folder (default: notebooks/)
    and the repository importable; return the text of every code cell's outputs."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    path = os.path.join(ROOT, "notebooks", name)
    nb = nbformat.read(path, as_version=4)
    env_path = os.environ.get("PYTHONPATH", "")
    os.environ["PYTHONPATH"] = ROOT + (os.pathsep + env_path if env_path else "")
    try:
        where = cwd or os.path.dirname(path)
        client = nbclient.NotebookClient(nb, timeout=timeout, kernel_name="python3",
                                         resources={"metadata": {"path": where}})
        client.execute()
    finally:
        os.environ["PYTHONPATH"] = env_path
    return "".join(
        o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
    )
