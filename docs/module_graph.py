"""Print the import graph of a package as a Mermaid diagram (for ``docs/architecture.md``).

Usage::

    python3 docs/module_graph.py jlwpr      # the library's modules and their imports
    python3 docs/module_graph.py sweeps dynamics

Reads the imports with ``ast`` (nothing is imported or run) and draws an arrow from a module
to every module of the same packages it imports; a package's ``__init__`` (which re-exports)
is left out of the picture. It also reports import circles.
"""

from __future__ import annotations

import ast
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def modules(packages: list[str]) -> dict[str, pathlib.Path]:
    """Dotted module name -> file, for every ``.py`` of the packages."""
    out = {}
    for pkg in packages:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = f.relative_to(ROOT).with_suffix("").parts
            name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
            out[name] = f
    return out


def imports(name: str, path: pathlib.Path, known: set[str]) -> set[str]:
    """The modules of ``known`` that the module ``name`` imports."""
    is_pkg = path.name == "__init__.py"
    here = name.split(".") if is_pkg else name.split(".")[:-1]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = here[: len(here) - node.level + 1] if node.level else []
            mod = ".".join(base + ([node.module] if node.module else []))
            # ``from pkg import sub`` imports the module pkg.sub (and runs pkg's __init__,
            # which is not drawn); ``from mod import name`` imports mod
            targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in known else mod
                       for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in known:
                t = t.rpartition(".")[0]
            if t and t != name:
                found.add(t)
    return found


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every import circle, each once (depth-first search)."""
    seen, out = set(), []

    def walk(node: str, path: list[str]) -> None:
        for nxt in sorted(graph[node]):
            if nxt in path:
                cyc = path[path.index(nxt):]
                key = frozenset(cyc)
                if key not in seen:
                    seen.add(key)
                    out.append(cyc + [nxt])
            elif len(path) < len(graph):
                walk(nxt, path + [nxt])

    for n in sorted(graph):
        walk(n, [n])
    return out


def main(packages: list[str]) -> None:
    mods = modules(packages)
    graph = {m: imports(m, f, set(mods)) for m, f in mods.items()}

    def short(m: str) -> str:
        return m.replace("._src.", ".")

    print("```mermaid")
    print("graph TD")
    for m in sorted(graph):
        if mods[m].name == "__init__.py":
            continue
        for t in sorted(graph[m]):
            print(f"  {short(m).replace('.', '_')}[{short(m)}] --> {short(t).replace('.', '_')}"
                  f"[{short(t)}]")
    print("```")
    found = circles(graph)
    print(f"\nimport circles: {len(found)}", *(" -> ".join(c) for c in found), sep="\n")


if __name__ == "__main__":
    main(sys.argv[1:] or ["jlwpr"])
