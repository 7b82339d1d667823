"""The layers as the imports say them, read from the source with ast (nothing is imported or
executed): the web layer and the tuner do not depend on the command line, routers do not
reach into each other's private names, the pure core imports no shell, and app/ has no
import circle.

Every import counts, also one inside a function: a deferred import is still a dependency,
and deferring one is how a circle hides (cli -> server -> main -> api.compare -> cli went
through two function-level imports). Only imports under `if TYPE_CHECKING:` are left out:
they never run.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Import:
    module: str  # the importing module, e.g. app.api.compare
    target: str  # the module imported, e.g. app.cli (a name of a package resolves to it)
    names: tuple[str, ...]  # what `from X import ...` takes; () for `import X`
    line: int


def _modules(package: str) -> dict[str, Path]:
    out = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


MODULES = {**_modules("app"), **_modules("kb"), **_modules("sim")}


def _resolve(name: str) -> str:
    """The project module an import names (app.api.deps.Store -> app.api.deps), or the name
    itself for a module outside the project."""
    probe = name
    while probe and probe not in MODULES:
        probe = probe.rpartition(".")[0]
    return probe or name


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def imports_of(module: str) -> list[Import]:
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8"))
    found: list[Import] = []
    package = module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            for child in node.orelse:
                visit(child)
            return
        if isinstance(node, ast.Import):
            for alias in node.names:
                found.append(Import(module, _resolve(alias.name), (), node.lineno))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from . import x, from ..api import deps
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            for alias in node.names:
                full = f"{base}.{alias.name}"
                target = full if full in MODULES else _resolve(base)
                found.append(Import(module, target, (alias.name,), node.lineno))
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(tree)
    return found


ALL = [imp for m in MODULES for imp in imports_of(m)]


def _where(imp: Import) -> str:
    return f"{MODULES[imp.module].relative_to(ROOT)}:{imp.line}"


def test_the_walk_sees_imports_at_every_level() -> None:
    # Checked on this file's own kind of code, so that a walk that saw nothing cannot pass.
    cli = [imp.target for imp in imports_of("app.cli")]
    assert "app.flags" in cli and "app.runs" in cli  # module level
    assert "app.server" in cli  # inside _serve
    assert "app.tune.command" in cli  # inside build_parser


@pytest.mark.parametrize("layer", ["app.api", "app.tune"])
def test_the_web_layer_and_the_tuner_do_not_import_the_command_line(layer: str) -> None:
    bad = sorted(
        {_where(i) for i in ALL if i.module.startswith(layer + ".") and i.target == "app.cli"}
    )
    assert bad == [], f"{layer} imports app.cli (share it through app.runs or app.flags): {bad}"


def test_no_module_imports_a_routers_private_name() -> None:
    bad = [
        f"{_where(i)} takes {name} from {i.target}"
        for i in ALL
        for name in i.names
        if i.target.startswith("app.api.") and name.startswith("_")
    ]
    assert bad == [], f"share it through app/api/deps.py: {bad}"


def test_the_exercises_do_not_import_the_live_sessions() -> None:
    bad = [_where(i) for i in imports_of("app.exercises") if i.target.startswith("app.live")]
    assert bad == []


@pytest.mark.parametrize(("layer", "forbidden"), [("sim", ("kb", "app")), ("kb", ("app",))])
def test_the_core_imports_no_shell(layer: str, forbidden: tuple[str, ...]) -> None:
    bad = [
        f"{_where(i)} imports {i.target}"
        for i in ALL
        if i.module.split(".")[0] == layer and i.target.split(".")[0] in forbidden
    ]
    assert bad == []


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every circle a depth-first walk meets (each once, as a path back to its start)."""
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def walk(node: str, path: list[str]) -> None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                cycles.append([*path[path.index(nxt) :], nxt])
            elif nxt not in state:
                walk(nxt, path)
        path.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            walk(node, [])
    return cycles


def test_the_cycle_finder_finds_a_circle() -> None:
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_app_has_no_import_circle() -> None:
    graph: dict[str, set[str]] = {m: set() for m in MODULES if m.startswith("app")}
    for imp in ALL:
        if imp.module in graph and imp.target in graph and imp.target != imp.module:
            graph[imp.module].add(imp.target)
    assert _cycles(graph) == []
