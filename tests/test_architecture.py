"""The package's architecture as rules: imports only go down the pipeline, no import loops,
the evaluator and the benchmarks never reach into the training loop, modules stay small.

Every ``import`` of a ``nerf`` module counts, at module level or inside a function (a lazy
import is still a dependency); only ``if TYPE_CHECKING:`` blocks are left out.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from conftest import REPO

PACKAGE = REPO / "nerf"

STAGES = [
    ("nerf.errors", "nerf.runtime", "nerf.resources", "nerf.schema", "nerf.distributed"),
    ("nerf.io", "nerf.cameras", "nerf.distortion", "nerf.metrics"),
    ("nerf.fields", "nerf.reference"),
    ("nerf.render", "nerf.scene"),
    ("nerf.data", "nerf.losses"),
    ("nerf.config",),
    ("nerf.train",),
    ("nerf.geometry",),
    ("nerf.evaluate", "nerf.export"),
    ("nerf.bench", "nerf.gallery"),
    ("nerf.cli",),
    ("nerf.console",),
]
"""Pipeline stages from the bottom up: a module may import its own stage (without loops) and
the stages below it, never one above."""

MAX_LINES = 500


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def _resolve(target: str) -> str | None:
    """The most specific known module named by ``target`` (``nerf.a.b.name`` -> ``nerf.a.b``)."""
    while target and target not in MODULES:
        target = target.rpartition(".")[0]
    return target or None


def _imports(name: str) -> set[str]:
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "nerf":
                    found.add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                module = ".".join([*base, node.module] if node.module else base)
            else:
                module = node.module or ""
            if module.split(".")[0] == "nerf":
                for alias in node.names:
                    found.add(f"{module}.{alias.name}")
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text(encoding="utf-8")))
    resolved = {_resolve(target) for target in found}
    return {module for module in resolved if module and module != name}


GRAPH = {name: _imports(name) for name in MODULES}


def _stage(name: str) -> int:
    if name == "nerf":
        return len(STAGES)  # the public API re-exports from everywhere below
    for index, prefixes in enumerate(STAGES):
        if any(name == p or name.startswith(p + ".") for p in prefixes):
            return index
    raise AssertionError(f"{name} belongs to no stage of the pipeline; add it to STAGES")


def test_every_module_belongs_to_a_stage():
    assert all(0 <= _stage(name) <= len(STAGES) for name in MODULES)


def test_imports_only_go_down_the_pipeline():
    upward = [
        f"{name} (stage {_stage(name)}) imports {target} (stage {_stage(target)})"
        for name, targets in sorted(GRAPH.items())
        for target in sorted(targets)
        if _stage(target) > _stage(name)
    ]
    assert not upward, "\n".join(upward)


def test_no_import_loops():
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    loops = []

    def walk(name: str, path: list[str]) -> None:
        state[name] = 1
        for target in sorted(GRAPH[name]):
            if state.get(target) == 1:
                loops.append(" -> ".join([*path[path.index(target) :], target]))
            elif target not in state:
                walk(target, [*path, target])
        state[name] = 2

    for name in sorted(GRAPH):
        if name not in state:
            walk(name, [name])
    assert not loops, "\n".join(loops)


def _reaches(source: str) -> set[str]:
    seen, todo = set(), [source]
    while todo:
        for target in GRAPH[todo.pop()]:
            if target not in seen:
                seen.add(target)
                todo.append(target)
    return seen


@pytest.mark.parametrize(
    "name", ["nerf.evaluate", "nerf.export", "nerf.geometry", "nerf.bench", "nerf.render.image"]
)
def test_evaluation_and_benchmarks_never_import_the_training_loop(name):
    modules = [m for m in MODULES if m == name or m.startswith(name + ".")]
    for module in modules:
        assert "nerf.train.loop" not in _reaches(module), module


def test_modules_stay_small():
    large = {
        name: n
        for name, path in MODULES.items()
        if (n := len(path.read_text(encoding="utf-8").splitlines())) > MAX_LINES
    }
    assert not large, f"modules over {MAX_LINES} lines (one concept each?): {large}"


def test_the_rules_see_real_imports():
    """The parser itself: known edges of the pipeline are found."""
    assert "nerf.render.dense" in GRAPH["nerf.render.image"]
    assert "nerf.train.checkpoint" in GRAPH["nerf.evaluate"]
    assert "nerf.train.state" in _reaches("nerf.train.loop")


@pytest.mark.parametrize(
    "name", sorted(n for n, p in MODULES.items() if "__all__" in p.read_text())
)
def test_every_exported_name_exists(name):
    import importlib

    module = importlib.import_module(name)
    missing = [n for n in module.__all__ if not hasattr(module, n)]
    assert not missing, f"{name}.__all__ names {missing}, which it does not define"
