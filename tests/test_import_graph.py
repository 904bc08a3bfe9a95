"""The package's modules form layers: no import circle, counting function-local imports too.

A function-local import of a murre module hides a dependency from the top of the file, but it is one all
the same (and was how the circle evaluation.harness -> reconstruct -> fusion.evaluate -> evaluation -> harness
was kept working).  The graph is built from the source with ``ast``: every ``import murre...`` /
``from murre... import`` anywhere in a module is an edge to the deepest murre module it names.
"""
import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _modules(root: Path) -> dict[str, Path]:
    out = {}
    for p in sorted((root / "murre").rglob("*.py")):
        parts = list(p.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def _resolve(name: str, mods) -> str | None:
    while name and name not in mods:
        name = name.rpartition(".")[0]
    return name or None


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """module -> the murre modules it imports (anywhere in the file)."""
    mods = _modules(root)
    graph = {}
    for m, p in mods.items():
        pkg = m if p.name == "__init__.py" else m.rpartition(".")[0]
        out = set()
        for node in ast.walk(ast.parse(p.read_text(), str(p))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                # ``from murre.x import y``: y may be a submodule (murre.x.y) or a name in murre.x
                targets = [f"{mod}.{a.name}" if f"{mod}.{a.name}" in mods else mod for a in node.names]
            else:
                continue
            for t in targets:
                if t == "murre" or t.startswith("murre."):
                    r = _resolve(t, mods)
                    if r and r != m:
                        out.add(r)
        graph[m] = out
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_cycles():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}}
    assert cycles(g) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_the_graph_sees_function_local_and_relative_imports(tmp_path):
    pkg = tmp_path / "murre"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("from .b import f\n")
    (pkg / "a.py").write_text("def g():\n    from murre.sub import b\n")
    (pkg / "sub" / "b.py").write_text("import murre.a\n\ndef f():\n    from murre.sub.c import x\n")
    (pkg / "sub" / "c.py").write_text("x = 1\n")
    g = import_graph(tmp_path)
    assert g["murre.a"] == {"murre.sub.b"}
    assert g["murre.sub.b"] == {"murre.a", "murre.sub.c"}
    assert g["murre.sub"] == {"murre.sub.b"}
    assert cycles(g) == [["murre.a", "murre.sub.b"]]


def test_murre_has_no_import_cycle():
    graph = import_graph()
    assert len(graph) > 50  # the walk found the package
    found = cycles(graph)
    if found:
        lines = [f"{' <-> '.join(c)}: " + "; ".join(f"{a} -> {', '.join(sorted(graph[a] & set(c)))}" for a in c)
                 for c in found]
        pytest.fail("import cycles in murre/:\n" + "\n".join(lines))


def test_layers():
    """Metrics at the bottom, benchmark drivers at the top: nothing below imports murre.benchmarks, and
    murre.evaluation's metrics import no pipeline stage."""
    graph = import_graph()
    for m, deps in graph.items():
        if not m.startswith("murre.benchmarks"):
            assert not {d for d in deps if d.startswith("murre.benchmarks")}, (m, deps)
    for m in ("murre.evaluation.metrics", "murre.evaluation.common", "murre.core.errors", "murre.scene.images"):
        assert graph[m] <= {"murre.core.errors", "murre.scene", "murre.scene.importers", "murre.core.atomic",
                            "murre.evaluation.common"}, (m, graph[m])
