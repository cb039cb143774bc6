"""The structure holds: pure algorithm packages, drivers below the daemon, no import cycles, and
modules and module docstrings of a readable size (issue 16).

Read from the source with :mod:`ast`, never by importing it. Every ``KNOWN_*`` allowlist below
is what was found when the rule was written, outside the files that introduced it: it must only
shrink. A new violation fails; so does an entry that is no longer one (remove it) or an
allowlisted module that grew.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]
TOP_PACKAGES = ("marted", "drivers")
ALGORITHM_PACKAGES = ("marted.attitude", "marted.localization", "marted.perception", "marted.planning")
# Nothing that waits, keeps time, touches a device, a socket or a file, or runs the rover.
IMPURE = ("asyncio", "marted.clock", "marted.hal", "marted.io", "marted.sim", "marted.daemon", "marted.mission",
          "marted.tasks", "drivers", "marted.drivers", "socket", "serial", "can", "Phidget22", "threading", "time")
DRIVERS_MUST_NOT_IMPORT = ("marted.daemon", "marted.mission", "marted.tasks", "marted.sim")
FILE_METHODS = {"read_text", "read_bytes", "write_text", "write_bytes", "tofile"}
FILE_FUNCTIONS = {("os", "open"), ("io", "open"), ("gzip", "open"), ("np", "load"), ("np", "save"),
                  ("np", "savez"), ("np", "savez_compressed"), ("np", "loadtxt"), ("np", "savetxt"),
                  ("np", "fromfile"), ("np", "genfromtxt")}
MAX_MODULE_LINES = 400
MAX_DOCSTRING_LINES = 15

# (module, what it imports or calls) found in the algorithm packages and the drivers. The
# emulators' device models stream the simulated arena and rover: by design, the only driver
# modules that see the simulator (the real drivers never do).
KNOWN_IMPURE: set[tuple[str, str]] = {
    ("drivers.can.emulator", "marted.sim"),
    ("drivers.hokuyo.scan_source", "marted.sim"),
}
# Import cycles (strongly connected modules); a cycle may shrink to a part of one of these.
KNOWN_CYCLES: list[frozenset[str]] = [
]
# Modules over MAX_MODULE_LINES: path -> its length when allowlisted.
KNOWN_LONG_MODULES: dict[str, int] = {
    "drivers/hokuyo/client.py": 401,
    "marted/io/recorder.py": 446,
    "marted/sim/world.py": 406,
}
# Module docstrings over MAX_DOCSTRING_LINES: path -> their length when allowlisted.
KNOWN_LONG_DOCSTRINGS: dict[str, int] = {
}


@dataclass(frozen=True)
class Module:
    name: str  # dotted; a package's __init__ is the package
    path: Path
    tree: ast.Module

    @property
    def rel(self) -> str:
        return self.path.relative_to(ROOT).as_posix()

    @property
    def is_package(self) -> bool:
        return self.path.name == "__init__.py"


@cache
def modules() -> dict[str, Module]:
    out = {}
    for top in TOP_PACKAGES:
        for path in sorted((ROOT / top).rglob("*.py")):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            name = ".".join(parts)
            out[name] = Module(name, path, ast.parse(path.read_text(encoding="utf-8"), str(path)))
    return out


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _walk(nodes: list[ast.stmt], *, module_level: bool, type_checking: bool) -> Iterator[ast.AST]:
    """Every node under ``nodes``; with ``module_level`` not into functions, and not into
    ``if TYPE_CHECKING:`` bodies unless ``type_checking``."""
    for node in nodes:
        if isinstance(node, ast.If) and _is_type_checking(node.test) and not type_checking:
            yield from _walk(node.orelse, module_level=module_level, type_checking=type_checking)
            continue
        if module_level and isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield from (d for d in node.decorator_list)
            continue
        yield node
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.stmt):
                yield from _walk([child], module_level=module_level, type_checking=type_checking)
            else:
                yield from ast.walk(child)


def _base(module: Module, level: int) -> str:
    parts = module.name.split(".")
    keep = len(parts) - level + (1 if module.is_package else 0)
    return ".".join(parts[:keep])


def imported_names(module: Module, *, module_level: bool, type_checking: bool) -> set[str]:
    """Dotted names a module imports: for ``from a import b`` both ``a`` and ``a.b``."""
    out: set[str] = set()
    for node in _walk(module.tree.body, module_level=module_level, type_checking=type_checking):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(p for p in (_base(module, node.level), base) if p)
            out.add(base)
            out.update(f"{base}.{alias.name}" for alias in node.names if alias.name != "*")
    return out


def _matches(name: str, prefixes: tuple[str, ...]) -> str | None:
    for p in prefixes:
        if name == p or name.startswith(p + "."):
            return p
    return None


def file_calls(module: Module) -> set[str]:
    out = set()
    for node in ast.walk(module.tree):
        if not isinstance(node, ast.Call):
            continue
        f = node.func
        if isinstance(f, ast.Name) and f.id == "open":
            out.add("open()")
        elif isinstance(f, ast.Attribute):
            if f.attr in FILE_METHODS:
                out.add(f".{f.attr}()")
            elif isinstance(f.value, ast.Name) and (f.value.id, f.attr) in FILE_FUNCTIONS:
                out.add(f"{f.value.id}.{f.attr}()")
    return out


def impure_uses() -> set[tuple[str, str]]:
    found = set()
    for m in modules().values():
        if _matches(m.name, ALGORITHM_PACKAGES):
            for name in imported_names(m, module_level=False, type_checking=True):
                hit = _matches(name, IMPURE)
                if hit:
                    found.add((m.name, hit))
            found.update((m.name, call) for call in file_calls(m))
        elif _matches(m.name, ("drivers", "marted.drivers")):
            for name in imported_names(m, module_level=False, type_checking=True):
                hit = _matches(name, DRIVERS_MUST_NOT_IMPORT)
                if hit:
                    found.add((m.name, hit))
    return found


def import_graph() -> dict[str, set[str]]:
    """Module-level imports between marted and drivers modules (``from pkg import mod`` is an
    edge to the module, ``from pkg import name`` to the package)."""
    mods = modules()
    graph: dict[str, set[str]] = {}
    for m in mods.values():
        edges = set()
        for node in _walk(m.tree.body, module_level=True, type_checking=False):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(p for p in (_base(m, node.level), base) if p)
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
            for t in targets:
                while t and t not in mods:  # import a.b.c of a name inside a.b
                    t = t.rpartition(".")[0]
                if t and t != m.name:
                    edges.add(t)
        graph[m.name] = edges
    return graph


def cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out = []
    counter = 0
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            v, it = work[-1]
            for w in it:
                if w not in index:
                    index[w] = low[w] = counter
                    counter += 1
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                    break
                if w in on_stack:
                    low[v] = min(low[v], index[w])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = set()
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.add(w)
                        if w == v:
                            break
                    if len(comp) > 1:
                        out.append(frozenset(comp))
    return out


def docstring_lines(module: Module) -> int:
    doc = ast.get_docstring(module.tree, clean=False)
    return len(doc.splitlines()) if doc else 0


def module_lines(module: Module) -> int:
    return len(module.path.read_text(encoding="utf-8").splitlines())


# --- the checker itself, on made-up sources --------------------------------------------------

def _module(name: str, source: str, package: bool = False) -> Module:
    path = ROOT / (name.replace(".", "/") + ("/__init__.py" if package else ".py"))
    return Module(name, path, ast.parse(source))


def test_the_import_scan_sees_every_form_and_skips_type_checking() -> None:
    m = _module("marted.planning.x", "\n".join([
        "import asyncio, numpy as np",
        "from marted import clock",
        "from . import tiers",
        "from ..io.grid import read_grid",
        "from typing import TYPE_CHECKING",
        "if TYPE_CHECKING:",
        "    from marted.hal import Imu",
        "else:",
        "    import socket",
        "class A:",
        "    import threading",
        "def f():",
        "    import time",
    ]))
    top = imported_names(m, module_level=True, type_checking=False)
    assert {"asyncio", "numpy", "marted.clock", "marted.planning.tiers", "marted.io.grid.read_grid", "socket",
            "threading"} <= top
    assert "time" not in top and "marted.hal.Imu" not in top
    every = imported_names(m, module_level=False, type_checking=True)
    assert {"time", "marted.hal", "marted.hal.Imu"} <= every
    assert _matches("marted.io.grid.read_grid", IMPURE) == "marted.io" and _matches("marted.iox", IMPURE) is None
    assert _base(_module("marted.planning", "", package=True), 1) == "marted.planning"


def test_the_file_scan_sees_open_and_path_io() -> None:
    m = _module("marted.perception.x", "open('a')\nPath('b').read_text()\nnp.load('c')\nx.tofile('d')\n"
                                       "np.asarray(1)\nopen_grid()\n")
    assert file_calls(m) == {"open()", ".read_text()", "np.load()", ".tofile()"}


def test_cycles_are_found_and_acyclic_graphs_pass() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e2"}, "e2": {"e"}, "f": {"a"}}
    assert sorted(sorted(c) for c in cycles(graph)) == [["a", "b", "c"], ["e", "e2"]]
    assert cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


# --- the rules ------------------------------------------------------------------------------

def test_algorithm_packages_are_pure_and_drivers_stay_below_the_daemon() -> None:
    found = impure_uses()
    new = sorted(found - KNOWN_IMPURE)
    assert not new, ("algorithm packages may not wait, keep time, touch devices, sockets or files; drivers may "
                     f"not import the daemon, the mission, the task runner or the simulator: {new}")
    fixed = sorted(KNOWN_IMPURE - found)
    assert not fixed, f"no longer violations, remove them from KNOWN_IMPURE: {fixed}"


def test_no_import_cycles() -> None:
    found = cycles(import_graph())
    new = [sorted(c) for c in found if not any(c <= known for known in KNOWN_CYCLES)]
    assert not new, f"import cycles (module-level imports): {new}"
    fixed = [sorted(k) for k in KNOWN_CYCLES if not any(c & k for c in found)]
    assert not fixed, f"cycles gone, remove them from KNOWN_CYCLES: {fixed}"


def test_algorithm_modules_exist_where_the_rules_look() -> None:
    names = set(modules())
    for package in ALGORITHM_PACKAGES:
        assert any(n.startswith(package + ".") for n in names), package
    assert any(n.startswith("drivers.") for n in names)


@pytest.mark.parametrize(("rule", "limit", "known", "measure"), [
    ("module lines", MAX_MODULE_LINES, KNOWN_LONG_MODULES, module_lines),
    ("module docstring lines", MAX_DOCSTRING_LINES, KNOWN_LONG_DOCSTRINGS, docstring_lines),
], ids=["module_lines", "docstring_lines"])
def test_modules_and_docstrings_stay_readable(rule: str, limit: int, known: dict[str, int], measure) -> None:
    sizes = {m.rel: measure(m) for m in modules().values()}
    new = {p: n for p, n in sorted(sizes.items()) if n > limit and p not in known}
    assert not new, f"{rule} over {limit}: {new}"
    grown = {p: (known[p], sizes[p]) for p in sorted(known) if p in sizes and sizes[p] > known[p]}
    assert not grown, f"allowlisted {rule} grew (allowlisted, now): {grown}"
    fixed = sorted(p for p in known if sizes.get(p, 0) <= limit)
    assert not fixed, f"{rule} within {limit} now (or gone): remove from the allowlist: {fixed}"
