"""The package's import graph: no circle between modules and no import up the pipeline.

Every `import` and `from ... import` in brainslam_ti/**/*.py is read with ast, function-level ones included
(a lazy import is still a dependency). Stages, in the order they may import one another (a module imports only
its own stage and those before it): recording -> features -> decoders -> slam -> evaluation -> outputs ->
pipelines -> benches -> cli. `runtime/`, `geometry.py` and the package's `__init__` are shared: every stage may
import them, they import no stage.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = "brainslam_ti"
ROOT = Path(__file__).resolve().parents[1] / PACKAGE
STAGES = ("recording", "features", "decoders", "slam", "evaluation", "outputs", "pipelines", "benches", "cli")
SHARED = ("runtime", "geometry")


def module_name(path: Path, root: Path) -> str:
    """Dotted name of a .py file under root (the package folder); a package's __init__ is the package."""
    parts = [root.name, *path.relative_to(root).with_suffix("").parts]
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph(root: Path = ROOT) -> dict[str, set[str]]:
    """{module: the package's modules it imports}, over every .py file under root.

    `from pkg import name` is an edge to pkg.name when that is a module, else to pkg.
    """
    files = {module_name(p, root): p for p in sorted(root.rglob("*.py"))}
    graph: dict[str, set[str]] = {}
    for name, path in files.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[:len(package.split(".")) - node.level + 1]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                targets = [f"{source}.{a.name}" if f"{source}.{a.name}" in files else source for a in node.names]
            else:
                continue
            edges.update(t for t in targets if t in files and t != name)
        graph[name] = edges
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted; sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(found)


def rank(module: str) -> int:
    """Position of a module's stage in STAGES; -1 for the shared modules and the package itself."""
    parts = module.split(".")
    if len(parts) == 1 or parts[1] in SHARED:
        return -1
    if parts[1] not in STAGES:
        raise ValueError(f"{module} is in no stage: add its folder to STAGES or SHARED in tests/test_layout.py")
    return STAGES.index(parts[1])


def upward_imports(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    """(importer, imported) pairs where the imported module's stage comes after the importer's."""
    return sorted((a, b) for a, targets in graph.items() for b in targets if rank(b) > rank(a))


def test_the_checker_finds_a_circle_and_an_import_up_the_pipeline():
    graph = {"brainslam_ti.decoders.a": {"brainslam_ti.decoders.b"},
             "brainslam_ti.decoders.b": {"brainslam_ti.decoders.c"},
             "brainslam_ti.decoders.c": {"brainslam_ti.decoders.a", "brainslam_ti.geometry"},
             "brainslam_ti.geometry": set(),
             "brainslam_ti.slam.x": {"brainslam_ti.decoders.a", "brainslam_ti.runtime.log"},
             "brainslam_ti.runtime.log": set(),
             "brainslam_ti.recording.y": {"brainslam_ti.pipelines.z"},
             "brainslam_ti.pipelines.z": {"brainslam_ti.recording.y"}}
    assert cycles(graph) == [["brainslam_ti.decoders.a", "brainslam_ti.decoders.b", "brainslam_ti.decoders.c"],
                             ["brainslam_ti.pipelines.z", "brainslam_ti.recording.y"]]
    assert upward_imports(graph) == [("brainslam_ti.recording.y", "brainslam_ti.pipelines.z")]
    assert cycles({"brainslam_ti.slam.x": {"brainslam_ti.decoders.a"}, "brainslam_ti.decoders.a": set()}) == []
    with pytest.raises(ValueError, match="in no stage"):
        rank("brainslam_ti.misc.m")


def test_the_graph_reads_relative_function_level_and_from_package_imports(tmp_path):
    pkg = tmp_path / PACKAGE
    (pkg / "slam").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "geometry.py").write_text("")
    (pkg / "slam" / "__init__.py").write_text("from .core import run\n")
    (pkg / "slam" / "core.py").write_text("def run():\n    from ..cli import main\n    from .. import geometry\n")
    (pkg / "cli.py").write_text("import brainslam_ti.slam\n")
    graph = import_graph(pkg)
    assert graph == {"brainslam_ti": set(), "brainslam_ti.geometry": set(),
                     "brainslam_ti.slam": {"brainslam_ti.slam.core"},
                     "brainslam_ti.slam.core": {"brainslam_ti.cli", "brainslam_ti.geometry"},
                     "brainslam_ti.cli": {"brainslam_ti.slam"}}
    assert cycles(graph) == [["brainslam_ti.cli", "brainslam_ti.slam", "brainslam_ti.slam.core"]]
    assert upward_imports(graph) == [("brainslam_ti.slam.core", "brainslam_ti.cli")]


def test_the_package_has_no_import_circle():
    assert cycles(import_graph()) == []


def test_no_module_imports_up_the_pipeline():
    graph = import_graph()
    assert len(graph) > 40  # the walk found the package
    assert upward_imports(graph) == []
