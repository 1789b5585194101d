"""Imports point down only: a walk over the installed packages' sources fails on an upward import or a cycle.

The layers, bottom to top (a module may import its own layer or a lower one):

0. ``backbone``, ``heads`` -- the network; nothing from the pipeline.
1. ``mast3r_sfm_dpp.core`` -- errors, atomic files, hashes, result types, conventions.
2. ``mast3r_sfm_dpp.network``, ``mast3r_sfm_dpp.distributed`` -- loading the network, torchrun ranks.
3-9. ``mast3r_sfm_dpp.sfm``, one rank per stage in pipeline order.
10. tools built on the pipeline: ``classifier``, ``geo``, ``testing`` (synthetic scenes; ``synthetic`` is its old path).
11. ``integrations`` (COLMAP, viewer tooling); 12. ``cli``; 13. the package root and compatibility paths.
"""
from __future__ import annotations

import ast
import importlib.util
from collections import defaultdict
from pathlib import Path

import pytest

PROJECT = ("backbone", "heads", "mast3r_sfm_dpp")
LAYERS: list[tuple[str, int]] = [
    ("backbone", 0), ("heads", 0),
    ("mast3r_sfm_dpp.core", 1),
    ("mast3r_sfm_dpp.network", 2), ("mast3r_sfm_dpp.distributed", 2),
    ("mast3r_sfm_dpp.sfm.layout", 3), ("mast3r_sfm_dpp.sfm.images", 3),
    ("mast3r_sfm_dpp.sfm.scene_graph", 4),
    ("mast3r_sfm_dpp.sfm.pairwise", 5),
    ("mast3r_sfm_dpp.sfm.filter", 6),
    ("mast3r_sfm_dpp.sfm.align", 7), ("mast3r_sfm_dpp.sfm.dense", 7),
    ("mast3r_sfm_dpp.sfm.export", 8),
    ("mast3r_sfm_dpp.sfm.pipeline", 9), ("mast3r_sfm_dpp.sfm", 9),
    ("mast3r_sfm_dpp.classifier", 10), ("mast3r_sfm_dpp.geo", 10), ("mast3r_sfm_dpp.testing", 10),
    ("mast3r_sfm_dpp.synthetic", 10),
    ("mast3r_sfm_dpp.integrations", 11),
    ("mast3r_sfm_dpp.cli", 12),
    ("mast3r_sfm_dpp.pipeline", 13), ("mast3r_sfm_dpp.scoring", 13), ("mast3r_sfm_dpp.pairwise", 13),
    ("mast3r_sfm_dpp.__main__", 13), ("mast3r_sfm_dpp", 13),
]


def layer_of(module: str) -> int:
    """Rank of ``module``: the longest matching prefix in :data:`LAYERS`."""
    best = None
    for prefix, rank in LAYERS:
        if (module == prefix or module.startswith(prefix + ".")) and (best is None or len(prefix) > len(best[0])):
            best = (prefix, rank)
    if best is None:
        raise KeyError(f"{module} is in no layer: add it to LAYERS")
    return best[1]


def source_files() -> dict[str, Path]:
    """Module name -> source file, for every module of the installed project packages."""
    modules = {}
    for package in PROJECT:
        spec = importlib.util.find_spec(package)
        assert spec is not None and spec.submodule_search_locations, f"{package} is not installed"
        root = Path(next(iter(spec.submodule_search_locations)))
        for path in root.rglob("*.py"):
            parts = (package, *path.relative_to(root).with_suffix("").parts)
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def import_graph(modules: dict[str, Path]) -> dict[str, set[str]]:
    """Module -> project modules it imports (anywhere in the file: top level, functions, TYPE_CHECKING)."""
    graph: dict[str, set[str]] = defaultdict(set)
    for name, path in modules.items():
        is_package = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = name.split(".") if is_package else name.split(".")[:-1]
                    anchor = anchor[:len(anchor) - node.level + 1]
                    base = ".".join([*anchor, *([base] if base else [])])
                # "from pkg import mod" imports the submodule when there is one
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
            for target in targets:
                while target and target not in modules:
                    target = target.rpartition(".")[0]
                if target and target.split(".")[0] in PROJECT and target != name:
                    graph[name].add(target)
    return graph


def upward_imports(graph: dict[str, set[str]]) -> list[str]:
    """``'a (rank) -> b (rank)'`` for every import of a higher layer."""
    return sorted(f"{a} ({layer_of(a)}) -> {b} ({layer_of(b)})"
                  for a, targets in graph.items() for b in targets if layer_of(b) > layer_of(a))


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


@pytest.fixture(scope="module")
def project_graph() -> dict[str, set[str]]:
    return import_graph(source_files())


def test_every_module_has_a_layer():
    for module in source_files():
        layer_of(module)


def test_network_packages_import_nothing_from_the_pipeline(project_graph):
    bad = [f"{a} -> {b}" for a, targets in project_graph.items() if a.split(".")[0] in ("backbone", "heads")
           for b in targets if b.startswith("mast3r_sfm_dpp")]
    assert not bad, "backbone/ and heads/ must not import mast3r_sfm_dpp:\n" + "\n".join(bad)


def test_imports_point_down(project_graph):
    bad = upward_imports(project_graph)
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_no_import_cycles(project_graph):
    cycles = import_cycles(project_graph)
    assert not cycles, "import cycles:\n" + "\n".join(" <-> ".join(c) for c in cycles)


def test_checker_catches_an_upward_import_and_a_cycle():
    graph = {"backbone.model": {"mast3r_sfm_dpp.core.errors"},
             "mast3r_sfm_dpp.sfm.export.writer": {"mast3r_sfm_dpp.integrations.viewer.demo"},
             "mast3r_sfm_dpp.integrations.viewer.demo": {"mast3r_sfm_dpp.sfm.export.writer"}}
    assert upward_imports(graph) == ["backbone.model (0) -> mast3r_sfm_dpp.core.errors (1)",
                                     "mast3r_sfm_dpp.sfm.export.writer (8) -> "
                                     "mast3r_sfm_dpp.integrations.viewer.demo (11)"]
    assert import_cycles(graph) == [["mast3r_sfm_dpp.integrations.viewer.demo", "mast3r_sfm_dpp.sfm.export.writer"]]


def test_relative_imports_are_resolved(tmp_path):
    pkg = tmp_path / "mast3r_sfm_dpp" / "sfm" / "pairwise"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("from .stage import x\n")
    (pkg / "stage.py").write_text("from ..align import y\nx = 1\n")
    (tmp_path / "mast3r_sfm_dpp" / "sfm" / "align.py").write_text("y = 2\n")
    modules = {"mast3r_sfm_dpp.sfm.pairwise": pkg / "__init__.py",
               "mast3r_sfm_dpp.sfm.pairwise.stage": pkg / "stage.py",
               "mast3r_sfm_dpp.sfm.align": tmp_path / "mast3r_sfm_dpp" / "sfm" / "align.py"}
    graph = import_graph(modules)
    assert graph["mast3r_sfm_dpp.sfm.pairwise"] == {"mast3r_sfm_dpp.sfm.pairwise.stage"}
    assert graph["mast3r_sfm_dpp.sfm.pairwise.stage"] == {"mast3r_sfm_dpp.sfm.align"}
    assert upward_imports(graph) == ["mast3r_sfm_dpp.sfm.pairwise.stage (5) -> mast3r_sfm_dpp.sfm.align (7)"]
