"""The paired replan/scratch timing behind the sweep bench cases sorts calls as it should."""

from __future__ import annotations

import numpy as np

from marted.bench.cases_planning import paired_times
from marted.config import PlanningConfig, RoverConfig
from marted.messages import Cell, OccupancyGrid, Waypoint
from marted.planning.layout import random_rmc_layout


def test_paired_times_split_sweeps_from_new_fields():
    grid = random_rmc_layout(1, 0.05).grid
    rock = grid.cells.copy()
    rock[30:33, 60:63] = Cell.CONVEX  # a sweep's rock: part of the grid changed
    swept = OccupancyGrid(grid.origin_x_m, grid.origin_y_m, grid.resolution_m, rock, grid.depth_m, 1.0)
    fresh = random_rmc_layout(2, 0.05).grid  # a different layout: a new field
    start = Waypoint(0.75, 1.2, 0.0)
    stream = [(grid, start, (6.0, 2.0), None), (swept, start, (6.0, 2.0), None),
              (fresh, start, (6.0, 2.0), None)]
    out = paired_times(stream, RoverConfig(), PlanningConfig(), passes=2)
    assert len(out["replan_sweep"]) == len(out["scratch_sweep"]) == len(out["ratio_sweep"]) == 2
    assert len(out["replan_new_field"]) == len(out["scratch_new_field"]) == 2
    ratios = np.array(out["replan_sweep"]) / np.array(out["scratch_sweep"])
    assert np.allclose(ratios, out["ratio_sweep"])
    assert all(v > 0.0 for values in out.values() for v in values)
