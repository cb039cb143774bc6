"""The daemon cannot tell which backend it runs on, and never sees the simulator's truth.

The daemon's own modules (the composition, task steps, primitives, estimator core, faults, bus,
topics, mission) must not import the simulator or any driver, and must not read
``config.backends`` (the names of the backends): everything they know of a device comes through
the seams of :mod:`marted.hal` and the messages the devices produce.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3] / "marted"
DAEMON_MODULES = ["daemon.py", "steps.py", "primitives.py", "estimator.py", "faults.py", "bus.py", "topics.py",
                  "metrics.py", "mission.py", "travel.py"]
FORBIDDEN = ("marted.sim", "marted.drivers", "drivers", "marted.emulated", "Phidget22", "can", "serial")


def _imports(tree: ast.AST) -> list[str]:
    out: list[str] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.append(node.module)
    return out


@pytest.mark.parametrize("name", DAEMON_MODULES)
def test_daemon_modules_know_no_backend(name: str) -> None:
    tree = ast.parse((ROOT / name).read_text(encoding="utf-8"))
    bad = [m for m in _imports(tree) if any(m == f or m.startswith(f + ".") for f in FORBIDDEN)]
    assert bad == [], f"{name} imports {bad}"
    reads = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.Attribute) and n.attr in ("backends", "rig")]
    assert reads == [], f"{name} reads backend names or the simulated rig at lines {reads}"
