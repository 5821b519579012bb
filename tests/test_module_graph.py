"""The packages' import graph has no circle (`docs/module_graph.py`, which reads the imports
with ``ast``): a circle means two modules that can only be understood, and changed, together."""

import importlib.util
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _module_graph():
    spec = importlib.util.spec_from_file_location("module_graph", ROOT / "docs" / "module_graph.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_no_import_circle():
    mg = _module_graph()
    mods = mg.modules(["jlwpr", "dynamics", "sweeps", "benchmarks"])
    graph = {m: mg.imports(m, f, set(mods)) for m, f in mods.items()}
    assert "jlwpr._src.masks" in graph["jlwpr._src.search"]  # the graph sees real imports
    assert mg.circles(graph) == []


def test_a_circle_is_found():
    """The check itself: a graph with a circle reports it."""
    mg = _module_graph()
    assert mg.circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
