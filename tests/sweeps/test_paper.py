"""The protocol, the report and the command line of the paper's experiment.

The protocol is that of docs/experiment.md §6.
"""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from sweeps import protocol as proto
from sweeps import report
from tests.subprocess_run import ROOT


def test_eval_cycles():
    assert proto.TABLE1.eval_cycles() == (8, 20)
    assert proto.TABLE2.eval_cycles() == (13, 27)
    assert proto.TABLE1.n_cycles() == (9, 21)
    assert proto.QUICK1.eval_cycles() == (2, 2)


def test_tables_have_the_paper_format(tmp_path):
    rng = np.random.default_rng(0)
    res = {
        "ct": {"slow": rng.random((1, 6)), "fast": rng.random((1, 6))},
        "lwpr-full": {"slow": rng.random((9, 6)), "fast": rng.random((21, 6))},
        "lwpr-none": {"slow": rng.random((9, 6)), "fast": rng.random((21, 6))},
    }
    rows = report.table_rows("table1", res, proto.TABLE1)
    assert [r["row"] for r in rows[:4]] == ["Slow, initial", "Slow, 90 s", "Fast, initial", "Fast, 45 s"]
    assert rows[0]["paper"] == report.PAPER["table1"]["Slow, initial"]
    assert rows[4]["controller"] == "lwpr-none" and rows[4]["paper"] is None
    np.testing.assert_allclose(rows[1]["rms"], res["lwpr-full"]["slow"][8])
    md = report.write_table(str(tmp_path), "table1", rows, "Table 1")
    assert "| LWPR full prior | Slow, 90 s |" in md and "(0.60)" in md
    for ext in ("md", "csv", "json"):
        assert (tmp_path / f"table1.{ext}").exists()


def test_controllers_run_side_by_side_and_tables_keep_their_order():
    from sweeps import paper

    assert paper.jobs(None, 1) == 1 and paper.jobs(3, 5) == 3 and paper.jobs(8, 5) == 5
    assert paper.jobs(None, 99) == max(1, os.cpu_count() or 1)
    order = ["ct", "lwpr-full", "lwpr-none"]
    got = paper.Collected(results={"table1": {}})
    for name in ("lwpr-none", "ct", "lwpr-full"):  # finishing in another order than started
        done = paper.Collected(results={"table1": {name: {"slow": name}}},
                               timing={name: {"run_s": 1.0}})
        got.merge(done, order)
    assert list(got.results["table1"]) == order and set(got.timing) == set(order)


def _run_cli(args, tmp_path):
    env = dict(os.environ, PYTHONPATH=ROOT)
    out = tmp_path / "res"
    p = subprocess.run(
        [sys.executable, "-m", "sweeps.paper", *args, "--out", str(out), "--no-progress"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=3000,
    )
    assert p.returncode == 0, p.stderr[-3000:]
    return out, p.stdout


def _check_outputs(out):
    for name in ("table1.md", "table2.csv", "table2.json", "fig2_asterisk.png",
                 "learning_curves_table1.png", "rfs.png", "summary.json"):
        assert (out / name).exists(), name
    return json.loads((out / "summary.json").read_text())


@pytest.mark.slow
@pytest.mark.integration
def test_reduced_protocol_shape(tmp_path):
    """Smoke protocol: learning lowers the error; the trained full-prior learner beats CT."""
    out, stdout = _run_cli(["--protocol", "smoke", "--controllers", "full,full-residual"], tmp_path)
    s = _check_outputs(out)
    ct = np.mean(s["rms"]["table1"]["ct"]["slow"][0])
    for name in ("lwpr-full", "lwpr-full-residual"):
        slow = np.mean(s["rms"]["table1"][name]["slow"], axis=1)
        assert slow[-1] < slow[0], (name, slow)
    assert np.mean(s["rms"]["table1"]["lwpr-full-residual"]["slow"][-1]) < ct


@pytest.mark.slow
@pytest.mark.integration
def test_quick_command_end_to_end(tmp_path):
    """The README's main command on its default (quick) protocol writes every output and prints
    the tables; one learner beside CT, since the command's path is the same for all four."""
    out, stdout = _run_cli(["--controllers", "full"], tmp_path)  # quick is the default protocol
    s = _check_outputs(out)
    assert s["protocol"] == "quick"
    assert "Table 1" in stdout and "real time" in stdout


@pytest.mark.slow
@pytest.mark.integration
def test_notebook_runs(tmp_path):
    import nbformat
    from nbclient import NotebookClient

    nb = nbformat.read(os.path.join(ROOT, "notebooks", "paper.ipynb"), as_version=4)
    os.environ["JLWPR_PAPER_ARGS"] = f"--protocol smoke --controllers full --out {tmp_path / 'nb'}"
    try:
        NotebookClient(nb, timeout=3000, kernel_name="python3",
                       resources={"metadata": {"path": ROOT}}).execute()
    finally:
        os.environ.pop("JLWPR_PAPER_ARGS", None)
    assert (tmp_path / "nb" / "table1.md").exists()
