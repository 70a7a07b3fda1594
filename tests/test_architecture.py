"""The shape of the code, checked: layers (import-linter), no import circles, no private
names imported across modules. Lazy imports inside functions count like the others."""

from __future__ import annotations

import ast
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("gateway", "drivers", "twin_runtime", "firmware_mocks", "cloud")
LAYER_FOLDERS = ("core", "mcaplog", "uplink", "runtime", "cli")


def _modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _owner(name: str) -> str | None:
    """The project module that ``name`` (a module or a name in one) lives in."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str) -> Iterator[tuple[str, str, int]]:
    """(imported module, imported name or '', line) for every import in ``module``."""
    path = MODULES[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if (target := _owner(alias.name)) is not None:
                    yield target, "", node.lineno
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, *([node.module] if node.module else [])])
            for alias in node.names:
                full = f"{base}.{alias.name}"
                target = full if full in MODULES else _owner(base)
                if target is not None:
                    yield target, "" if full in MODULES else alias.name, node.lineno


def _graph() -> dict[str, set[str]]:
    return {m: {t for t, _, _ in _imports(m) if t != m} for m in MODULES}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    component = []
                    while True:
                        top = stack.pop()
                        on_stack.discard(top)
                        component.append(top)
                        if top == node:
                            break
                    if len(component) > 1:
                        found.append(sorted(component))
            elif child not in index:
                index[child] = low[child] = len(index)
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(sorted(graph[child]))))
            elif child in on_stack:
                low[node] = min(low[node], index[child])
    return found


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_circles_lazy_imports_included():
    assert _cycles(_graph()) == []


def test_no_private_names_imported_across_modules():
    private = [f"{m}:{line} imports {target}.{name}"
               for m in MODULES for target, name, line in _imports(m)
               if name.startswith("_") and not name.startswith("__") and target != m]
    assert private == []


def test_gateway_is_split_by_layer():
    top = sorted(p.name for p in (ROOT / "gateway").glob("*.py"))
    assert top == ["__init__.py"], f"gateway/ holds only its layers, not {top}"
    for layer in LAYER_FOLDERS:
        assert (ROOT / "gateway" / layer / "__init__.py").is_file()


def test_the_foundation_imports_nothing_else_of_the_project():
    reached = {t for m in MODULES if m.startswith("gateway.core")
               for t, _, _ in _imports(m) if not t.startswith("gateway.core")}
    assert reached == set()


def _run_tool(name: str, *args: str) -> None:
    """Run a test-extra tool of this venv in the checkout; skip when it is not installed."""
    exe = shutil.which(name, path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip(f"{name} is not installed (pip install -e '.[test]')")
    out = subprocess.run([exe, *args], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr


# The tools run as processes (seconds each): make test runs them, make check leaves them
# to make lint.
@pytest.mark.integration
def test_the_import_linter_contracts_hold():
    _run_tool("lint-imports", "--no-cache")


@pytest.mark.integration
def test_the_foundation_and_the_drivers_type_check():
    _run_tool("mypy", "--no-incremental")


@pytest.mark.integration
def test_ruff_is_clean():
    _run_tool("ruff", "check", ".")
