"""Where a leg cut short for a sweep may stop (``Travel.can_stop_at``).

A smoothed leg runs off the 45 deg lattice. Cut outside the Turn Grid with the rover more than
the alignment tolerance off the lattice, no tier had a path from there (held-out seed 2085
aborted so). The stop must leave the planner a start: a turn in place, an aligned heading, or
a small turn onto the lattice whose swept footprint is clear.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

from marted.config import Config
from marted.travel import Travel


def _travel(turnable: bool, rotation_clear: bool) -> tuple[Travel, list[tuple[float, float]]]:
    asked: list[tuple[float, float]] = []

    def can_rotate(x_m: float, y_m: float, yaw_from_rad: float, yaw_to_rad: float) -> bool:
        asked.append((yaw_from_rad, yaw_to_rad))
        return rotation_clear

    cfg = Config()
    rover = SimpleNamespace(can_turn_at=lambda x_m, y_m: turnable, can_rotate=can_rotate)
    return Travel(SimpleNamespace(d=rover, cfg=cfg, mc=cfg.mission)), asked  # type: ignore[arg-type]


def test_a_cut_stops_where_the_planner_has_a_start() -> None:
    off = math.radians(-114.2)  # 20.8 deg off -135 deg, as on seed 2085
    travel, asked = _travel(turnable=True, rotation_clear=False)
    assert travel.can_stop_at(1.0, 1.0, off) and not asked
    travel, asked = _travel(turnable=False, rotation_clear=False)
    assert travel.can_stop_at(1.0, 1.0, math.radians(-130.0)) and not asked  # within 10 deg
    assert not travel.can_stop_at(1.0, 1.0, off)
    assert asked == [(off, -0.75 * math.pi)]  # the small turn onto the nearest lattice heading
    travel, _ = _travel(turnable=False, rotation_clear=True)
    assert travel.can_stop_at(1.0, 1.0, off)
