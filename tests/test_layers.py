"""The import rules of docs/dev/architecture.md, read from the source: imports point down.

Each rule is what the map says; a change that breaks one fails here, naming the import.
"""

from __future__ import annotations

import ast
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

import pytest

import cellctl

ROOT = Path(cellctl.__file__).parent

#: the pure core: solver, config and the state rules know no I/O
PURE = {"closed_loop", "config", "contract", "faults", "labelling", "layout", "recipes_csv",
        "registration", "solver", "states", "transform", "transform_batch"}  # fmt: skip
#: what the pure core may not import, of the project's parts and of the libraries
IO_PARTS = {"audit", "calibration_store", "cli", "commands", "demo", "io", "live", "logs",
            "metrics", "record", "runtime", "sim", "systemd"}  # fmt: skip
IO_LIBRARIES = {"asyncio", "logging", "mcap", "pymodbus", "selectors", "serial", "socket",
                "structlog", "subprocess", "threading"}  # fmt: skip


def _module(path: Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, at_import: bool = False) -> set[str]:
    """The modules `path` imports: anywhere in it (a lazy import is a dependency too, and a
    string naming a module, as the CLI's command table does, is one), or with `at_import`
    those its import runs, with the packages above them that Python imports first."""
    name = _module(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in _import_time(tree) if at_import else ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            # `from cellctl.record import schemas` imports the module schemas, `from
            # cellctl.live import listen` the package's name (the package, then)
            found.update(f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base
                         for a in node.names)  # fmt: skip
        elif (not at_import and isinstance(node, ast.Constant)
              and isinstance(node.value, str) and node.value in MODULES):  # fmt: skip
            found.add(node.value)  # importlib.import_module of a name in a table
    if at_import:  # `import a.b.c` runs a and a.b first, unless this module is inside them
        found |= {parent for m in found for parent in _parents(m)
                  if not name.startswith(parent + ".")}  # fmt: skip
    return found


def _parents(module: str) -> list[str]:
    parts = module.split(".")
    return [".".join(parts[:k]) for k in range(1, len(parts))]


def _import_time(tree: ast.Module) -> list[ast.AST]:
    """The nodes a module's import runs: all but function bodies, the body of `if
    TYPE_CHECKING:` (its else runs) and of `if __name__ == "__main__":`."""
    out: list[ast.AST] = []
    todo: list[ast.AST] = list(tree.body)
    while todo:
        node = todo.pop()
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            continue
        out.append(node)
        if isinstance(node, ast.If) and ast.unparse(node.test) in (
                "TYPE_CHECKING", "typing.TYPE_CHECKING", "__name__ == '__main__'"):
            todo += node.orelse
            continue
        todo += ast.iter_child_nodes(node)
    return out


MODULES = {_module(p): p for p in sorted(ROOT.rglob("*.py"))}
GRAPH = {name: _imports(path) for name, path in MODULES.items()}


def _part(module: str) -> str:
    """A module's part of the map: `cellctl.io.robot` -> io, `cellctl.solver` -> solver."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _own(imports: set[str]) -> set[str]:
    return {m for m in imports if m in GRAPH}


def _offending(importers: set[str], forbidden: set[str]) -> list[str]:
    return sorted(f"{m} imports {t}" for m in GRAPH if _part(m) in importers
                  for t in _own(GRAPH[m]) if _part(t) in forbidden)  # fmt: skip


def test_the_project_modules_are_found() -> None:
    assert {"cellctl.solver", "cellctl.runtime.core", "cellctl.io.robot",
            "cellctl.record.writer", "cellctl.audit.verify"} <= set(GRAPH)  # fmt: skip
    assert "cellctl.record.schemas" in GRAPH["cellctl.live.server"]


def test_no_import_runs_back_up() -> None:
    """What importing a module imports forms no cycle, so an order of layers exists (a
    command's lazy import of what it runs, like `cellctl sim mocap --protocol qtm`, is
    not imported with the module)."""
    at_import = {m: _own(_imports(p, at_import=True)) - {m} for m, p in MODULES.items()}
    try:
        tuple(TopologicalSorter(at_import).static_order())
    except CycleError as err:
        pytest.fail(f"import cycle: {' -> '.join(err.args[1])}")


def test_the_pure_core_knows_no_io() -> None:
    assert _offending(PURE, IO_PARTS) == []
    libraries = sorted(f"{m} imports {t}" for m in GRAPH if _part(m) in PURE
                       for t in GRAPH[m] if t.split(".")[0] in IO_LIBRARIES)  # fmt: skip
    assert libraries == []


def test_the_drivers_know_no_states() -> None:
    assert _offending({"io"}, {"states", "runtime", "record", "audit", "live", "metrics",
                               "sim", "commands", "cli", "demo"}) == []  # fmt: skip


def test_only_the_cli_and_the_demo_sit_on_the_runtime() -> None:
    users = {_part(m) for m in GRAPH for t in _own(GRAPH[m]) if _part(t) == "runtime"}
    assert users <= {"runtime", "commands", "demo"}


def test_the_runtime_sits_below_the_cli_and_beside_no_audit() -> None:
    assert _offending({"runtime"}, {"audit", "commands", "cli", "demo", "sim"}) == []


def test_the_file_format_knows_no_audit_and_no_runtime() -> None:
    assert _offending({"record"}, {"audit", "runtime", "states", "live", "metrics", "sim",
                                   "commands", "cli", "demo"}) == []  # fmt: skip


def test_the_simulators_are_used_only_by_the_demo_and_the_cli() -> None:
    users = {_part(m) for m in GRAPH for t in _own(GRAPH[m]) if _part(t) == "sim"}
    assert users <= {"sim", "commands", "demo"}


def test_inside_the_runtime_imports_point_one_way() -> None:
    """core -> activities -> journal; core -> supervisor, monitoring; nothing imports core."""
    # the package itself is core (its __init__ re-exports CellRuntime)
    inner = {m: {"cellctl.runtime.core" if t == "cellctl.runtime" else t for t in _own(i)
                 if t.startswith("cellctl.runtime")} - {m}
             for m, i in GRAPH.items() if m.startswith("cellctl.runtime.")}  # fmt: skip
    allowed = {
        "cellctl.runtime.core": {"cellctl.runtime.activities", "cellctl.runtime.journal",
                                 "cellctl.runtime.supervisor", "cellctl.runtime.monitoring"},
        "cellctl.runtime.activities": {"cellctl.runtime.journal"},
    }  # fmt: skip
    for module, imported in inner.items():
        assert imported <= allowed.get(module, set()), module
    outside = [m for m, i in GRAPH.items() if "cellctl.runtime.core" in i
               and m not in ("cellctl.runtime", "cellctl.runtime.core")]  # fmt: skip
    assert outside == []
