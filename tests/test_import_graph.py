"""The package's modules form layers: no import circle, counting function-local imports too.

A function-local import of a murre module hides a dependency from the top of the file, but it is one all
the same (and was how the circle evaluation.harness -> reconstruct -> fusion.evaluate -> evaluation -> harness
was kept working).  The graph is built from the source with ``ast``: every ``import murre...`` /
``from murre... import`` anywhere in a module is an edge to the deepest murre module it names.
"""
import ast
import sys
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


# The packages in layers, bottom first: a module imports its own package and the layers below it, never one
# above or beside it.  ``murre`` itself (the version and the lazy ``MurrePipeline``) is the package's face.
# sfm sits above depth because SfM's last step writes each view's points with murre.depth.sparse, the
# depth stage's input format; depth knows nothing of SfM.
LAYERS = [
    ["murre.core"],
    ["murre.scene"],
    ["murre.depth"],
    ["murre.sfm"],
    ["murre.fusion"],
    ["murre.evaluation"],
    ["murre.export", "murre.datasets"],
    ["murre.training", "murre.reconstruct"],
    ["murre.benchmarks"],
]
RANK = {pkg: i for i, layer in enumerate(LAYERS) for pkg in layer}


def _package(module: str) -> str:
    return ".".join(module.split(".")[:2])


def test_every_package_has_a_layer():
    graph = import_graph()
    assert {_package(m) for m in graph} - {"murre"} == set(RANK)


def test_layers():
    """Shared infrastructure at the bottom, the stages in pipeline order above it, benchmark drivers at the
    top: every import between packages goes down."""
    bad = []
    for m, deps in import_graph().items():
        if m == "murre":
            continue
        for d in deps:
            a, b = _package(m), _package(d)
            if a != b and b != "murre" and RANK[b] >= RANK[a]:
                bad.append(f"{m} -> {d} ({a} is layer {RANK[a]}, {b} layer {RANK[b]})")
    assert not bad, "imports that do not go down a layer:\n" + "\n".join(sorted(bad))
    graph = import_graph()
    assert graph["murre.core.errors"] == set()
    assert {_package(d) for m in graph if _package(m) == "murre.core" for d in graph[m]} <= {"murre.core"}


def _local_imports(path: Path):
    """(line, statement, comment) of the imports of murre's own modules and the stdlib inside functions."""
    src = path.read_text()
    lines = src.splitlines()
    out = []
    for fn in ast.walk(ast.parse(src)):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for node in ast.walk(fn):
            if not isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            top = (node.names[0].name if isinstance(node, ast.Import) else node.module or "").split(".")[0]
            if top == "murre" or top in sys.stdlib_module_names:
                text = " ".join(lines[node.lineno - 1:node.end_lineno])
                out.append((node.lineno, ast.unparse(node), text.partition("#")[2].strip()))
    return sorted(set(out))


def test_function_local_imports_say_why():
    """Lazy loading of torch/diffusers/open3d/pycolmap is a feature; an import of murre's own modules or the
    stdlib inside a function is not, unless its line says why (``# lazy: diffusers``: the module it names
    imports a heavy library the importing module does not already import)."""
    bad = []
    for p in sorted((ROOT / "murre").rglob("*.py")):
        for line, stmt, why in _local_imports(p):
            if not why.startswith("lazy:"):
                bad.append(f"{p.relative_to(ROOT)}:{line}: {stmt}")
    assert not bad, "function-local imports without a '# lazy: <why>' comment:\n" + "\n".join(bad)


def test_the_local_import_check_reads_comments(tmp_path):
    f = tmp_path / "m.py"
    f.write_text("def f():\n    import json\n    from murre.depth import pipeline  # lazy: diffusers\n"
                 "    import torch\n")
    assert [(stmt, why) for _, stmt, why in _local_imports(f)] == [
        ("import json", ""), ("from murre.depth import pipeline", "lazy: diffusers")]
