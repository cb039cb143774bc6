"""Replanning: incremental maps equal a rebuild, and a replan equals a fresh plan."""

from __future__ import annotations

import math

import numpy as np
import pytest

from marted.config import PlanningConfig, RoverConfig
from marted.messages import Cell, OccupancyGrid, Waypoint
from marted.planning.layout import random_rmc_layout
from marted.planning.planner import Planner, PlanningError
from marted.planning.replan import NEW_FIELD_SHARE, Replanner, changed_windows
from marted.planning.tiers import TIERS, build_tier_maps

ROVER = RoverConfig()
PLANNING = PlanningConfig()


def mutate(grid: OccupancyGrid, rng: np.random.Generator) -> OccupancyGrid:
    """A new sweep: a few blobs of cells change class (and crater depths) somewhere."""
    cells = grid.cells.copy()
    depth = grid.depth_m.copy()
    rows, cols = cells.shape
    for _ in range(int(rng.integers(1, 4))):
        r, c = int(rng.integers(0, rows)), int(rng.integers(0, cols))
        size = int(rng.integers(1, 6))
        kind = int(rng.integers(0, 4))
        cells[r:r + size, c:c + size] = kind
        depth[r:r + size, c:c + size] = rng.uniform(0.02, 0.2) if kind == Cell.CONCAVE else np.nan
    if np.array_equal(cells, grid.cells):
        return mutate(grid, rng)
    return OccupancyGrid(grid.origin_x_m, grid.origin_y_m, grid.resolution_m, cells, depth, grid.t_s + 1.0)


def outcome(planner, grid, start, goal):
    """The plan, or the planning error it raised (a sweep may bury the start or goal)."""
    try:
        return planner.plan(grid, start, goal, 0.0)
    except PlanningError as err:
        return err


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("policy", ["traversable", "blocked"])
def test_incremental_maps_equal_a_rebuild(seed, policy):
    rng = np.random.default_rng(seed)
    planning = PLANNING.model_copy(update={"unknown_policy": policy})
    grid = random_rmc_layout(seed, 0.05).grid
    for _ in range(3):
        new = mutate(grid, rng)
        if seed % 2:
            # A change on the border and a shallow crater (tier 3 crosses it at a cost).
            cells, depth = new.cells.copy(), new.depth_m.copy()
            cells[0:3, 10:14] = Cell.CONVEX
            cells[30:33, 60:63] = Cell.CONCAVE
            depth[30:33, 60:63] = 0.01
            new = OccupancyGrid(0.0, 0.0, 0.05, cells, depth, new.t_s)
        _, windows = changed_windows(grid, new)
        assert windows
        for tier in TIERS:
            old = build_tier_maps(grid, tier, ROVER, planning)
            inc = build_tier_maps(new, tier, ROVER, planning, previous=old, windows=windows)
            full = build_tier_maps(new, tier, ROVER, planning)
            for name in ("obstacle", "shallow", "forward_free", "turn_free", "shallow_zone", "cost_straight",
                         "cost_diag"):
                assert np.array_equal(getattr(inc, name), getattr(full, name)), (tier, name)
            if tier == 3 and seed % 2:
                assert full.shallow_zone.any()
        grid = new


def test_a_new_field_starts_over_and_still_equals_a_fresh_plan():
    replanner = Replanner(ROVER, PLANNING)
    start, goal = Waypoint(0.9, 1.6, 0.0), (6.2, 2.0)
    replanner.plan(random_rmc_layout(0, 0.05).grid, start, goal)
    other = random_rmc_layout(1, 0.05).grid  # a new layout: more than NEW_FIELD_SHARE changed
    assert np.count_nonzero(other.cells != random_rmc_layout(0, 0.05).grid.cells) > NEW_FIELD_SHARE * other.cells.size
    result = replanner.plan(other, start, goal)
    assert replanner.stats.rebuilt and replanner.stats.patched_tiers == 0
    fresh = Planner(ROVER, PLANNING).plan(other, start, goal)
    assert (result.ok, result.tier, result.cost) == (fresh.ok, fresh.tier, fresh.cost)


def test_a_spread_change_rebuilds_the_maps_and_still_equals_a_fresh_plan():
    replanner = Replanner(ROVER, PLANNING)
    start, goal = Waypoint(0.9, 1.6, 0.0), (6.2, 2.0)
    grid = random_rmc_layout(0, 0.05).grid
    replanner.plan(grid, start, goal)
    cells = grid.cells.copy()
    for r, c in [(r, c) for r in (6, 26, 56, 72) for c in (40, 70, 100, 145)]:
        cells[r, c] = Cell.CONVEX  # 16 single cells far apart: few cells, many windows
    spread = OccupancyGrid(grid.origin_x_m, grid.origin_y_m, grid.resolution_m, cells, grid.depth_m, 1.0)
    result = replanner.plan(spread, start, goal)
    assert replanner.stats.windows >= 8 and not replanner.stats.rebuilt
    assert replanner.stats.patched_tiers == 0  # grown windows over REBUILD_SHARE: inflated afresh
    fresh = Planner(ROVER, PLANNING).plan(spread, start, goal)
    assert (result.ok, result.tier, result.cost) == (fresh.ok, fresh.tier, fresh.cost)


def test_replan_equals_a_fresh_plan_over_a_stream_of_sweeps():
    rng = np.random.default_rng(11)
    start = Waypoint(0.9, 1.6, 0.0)
    goal = (6.2, 2.0)
    replanner = Replanner(ROVER, PLANNING)
    fresh = Planner(ROVER, PLANNING)
    reused = searched = skipped = 0
    for seed in range(4):
        grid = random_rmc_layout(seed, 0.05).grid
        for _ in range(10):
            a = outcome(replanner, grid, start, goal)
            b = outcome(fresh, grid, start, goal)
            if isinstance(a, Exception):
                assert type(a) is type(b) and str(a) == str(b)
                grid = mutate(grid, rng)
                continue
            assert (a.ok, a.tier) == (b.ok, b.tier)
            assert a.cost == b.cost
            # An optimal path either way; the same waypoints when the same lattice path came back.
            if a.ok and np.array_equal(a.lattice, b.lattice):
                assert a.waypoints == b.waypoints
            reused += replanner.stats.reused
            skipped += replanner.stats.skipped_tiers
            searched += not replanner.stats.reused
            grid = mutate(grid, rng)
    # Every branch was exercised: reuse, search, and search skipping a tier known to fail.
    assert reused >= 5 and searched >= 5 and skipped >= 1


def test_reuse_only_when_the_change_cannot_matter():
    grid = random_rmc_layout(2, 0.05).grid
    start = Waypoint(0.9, 1.0, 0.0)
    goal = (6.2, 1.0)
    replanner = Replanner(ROVER, PLANNING)
    first = replanner.plan(grid, start, goal)
    assert first.ok and replanner.stats.rebuilt and first.expansions > 0
    # A rock far from the path (top-left corner of the mining area): the old answer stands.
    cells = grid.cells.copy()
    cells[70:74, 100:104] = Cell.CONVEX
    far = OccupancyGrid(0.0, 0.0, 0.05, cells, grid.depth_m)
    again = replanner.plan(far, start, goal)
    assert replanner.stats.reused and again.expansions == 0 and replanner.stats.patched_tiers == 1
    assert again.cost == first.cost and again.waypoints == first.waypoints
    # A rock on the path: search again, and agree with a fresh plan.
    r, c = (int(v) for v in first.lattice[len(first.lattice) // 2, :2])
    cells = far.cells.copy()
    cells[r - 2:r + 2, c - 2:c + 2] = Cell.CONVEX
    blocked = OccupancyGrid(0.0, 0.0, 0.05, cells, grid.depth_m)
    third = replanner.plan(blocked, start, goal)
    assert not replanner.stats.reused and third.expansions > 0
    assert third.cost > first.cost
    assert third.cost == Planner(ROVER, PLANNING).plan(blocked, start, goal).cost
    # Removing an obstacle can only make paths cheaper: never reused.
    fourth = replanner.plan(far, start, goal)
    assert not replanner.stats.reused and fourth.cost == pytest.approx(first.cost)
    # A new goal is a new query.
    replanner.plan(far, start, (6.0, 2.5))
    assert not replanner.stats.reused


def test_new_geometry_rebuilds():
    replanner = Replanner(ROVER, PLANNING)
    a = random_rmc_layout(0, 0.05).grid
    b = random_rmc_layout(0, 0.025).grid
    start, goal = Waypoint(0.9, 1.9, 0.0), (6.0, 1.9)
    replanner.plan(a, start, goal)
    result = replanner.plan(b, start, goal)
    assert replanner.stats.rebuilt and not replanner.stats.reused
    assert result.cost == Planner(ROVER, PLANNING).plan(b, start, goal).cost
    assert math.isfinite(result.cost)


def test_a_patch_against_maps_of_other_radii_rebuilds():
    grid = random_rmc_layout(3, 0.05).grid
    new = mutate(grid, np.random.default_rng(3))
    _, windows = changed_windows(grid, new)
    wider = PLANNING.model_copy(update={"margin_m": 0.15})
    old = build_tier_maps(grid, 1, ROVER, wider)  # other radii: nothing of it may be reused
    inc = build_tier_maps(new, 1, ROVER, PLANNING, previous=old, windows=windows)
    full = build_tier_maps(new, 1, ROVER, PLANNING)
    assert np.array_equal(inc.forward_free, full.forward_free) and np.array_equal(inc.turn_free, full.turn_free)
