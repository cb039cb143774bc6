"""The Phidgets udev rule matches exactly the Phidgets USB product range and grants plugdev 0660."""

from __future__ import annotations

import fnmatch
import re
from pathlib import Path

RULE = Path(__file__).resolve().parents[3] / "systemd" / "99-marted-phidgets.rules"


def _rules() -> list[str]:
    return [line for line in RULE.read_text().splitlines() if line.strip() and not line.startswith("#")]


def test_rule_covers_products_0030_to_00af_only() -> None:
    (rule,) = _rules()
    assert 'ATTRS{idVendor}=="06c2"' in rule
    match = re.search(r'ATTRS\{idProduct\}=="([^"]+)"', rule)
    assert match is not None
    # udev matches with shell globs, as fnmatch does.
    matched = [p for p in range(0x10000) if fnmatch.fnmatchcase(f"{p:04x}", match.group(1))]
    assert matched == list(range(0x0030, 0x00B0))


def test_rule_grants_group_plugdev_0660() -> None:
    (rule,) = _rules()
    assert 'MODE="0660"' in rule and 'GROUP="plugdev"' in rule
    assert 'SUBSYSTEM=="usb"' in rule
