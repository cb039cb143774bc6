"""Every package directory is listed in pyproject (find() cannot see drivers/ as marted.drivers).

marted/drivers is a symlink to ../drivers so that mypy and editors resolve marted.drivers too;
wheels are built from the package-dir mapping.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]


def test_every_subpackage_is_listed() -> None:
    listed = set(tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = set()
    for top, name in (("marted", "marted"), ("drivers", "marted.drivers")):
        for init in (REPO / top).rglob("__init__.py"):
            rel = init.parent.relative_to(REPO / top).parts
            found.add(".".join((name, *rel)))
    assert found == listed


def test_drivers_import_as_marted_drivers() -> None:
    import marted.drivers

    assert Path(marted.drivers.__file__).resolve().parent == REPO / "drivers"
