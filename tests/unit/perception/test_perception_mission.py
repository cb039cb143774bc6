"""Mission sweeps: whole generated worlds, the rover anywhere in the start and obstacle zones.

Sweeps as the daemon takes them in a mission (:func:`marted.bench.perception_scenes.mission_scene`):
the rover pitched and rolled on the terrain, the scan plane levelled with an attitude estimate a
few tenths of a degree off, the daemon's sweep and assembly, the shipped default configuration.
The full campaign (40 sweeps and more) is ``tools/detection_campaign.py --mission N``.

The eight world seeds are ones on which the previous detector marked false craters: 21 to 132
false CONCAVE cells each with the rim-shadow cue on (2, 13 and 51 also with it off), from rim
shadows cast toward a wall's foot and behind a crater's far rim, shadow walks into ground the
sweep never scanned, and rock flanks lifting the ground fit.
"""

from __future__ import annotations

import pytest

from marted.arena import ArenaMap
from marted.bench.perception_scenes import (
    Scene,
    in_view,
    marked,
    matches,
    mission_false,
    mission_scene,
)
from marted.config import Config
from marted.perception.detect import detect_sweep
from marted.perception.grid import arena_grid, mark_detection
from marted.sweeps import SWEEP_TAIL_SCANS

SEEDS = (2, 4, 13, 51, 59, 60, 69, 104)


@pytest.fixture(scope="module")
def scenes() -> list[Scene]:
    return [mission_scene(seed) for seed in SEEDS]


def test_mission_scene_is_what_the_daemon_flies(scenes: list[Scene]) -> None:
    s = scenes[0]
    assert s.config.perception == Config().perception
    assert s.sweep.scans == Config().sass.sweep_scans + SWEEP_TAIL_SCANS  # the servos catch up at the end
    # Pitched and rolled on the terrain: the sensor heights differ from the flat-ground mount.
    heights = [sc.sweep.positions_m[:, 2].mean() for sc in scenes]
    assert max(heights) - min(heights) > 0.005


def test_mission_sweeps_mark_no_false_obstacles_or_craters(scenes: list[Scene]) -> None:
    false_obstacles = false_cells = largest = 0
    seen = found = 0
    for seed, s in zip(SEEDS, scenes, strict=True):
        det = detect_sweep(s.sweep, s.config.perception, s.region)
        grid = mark_detection(arena_grid(ArenaMap.from_config(s.config.arena), s.config.perception.grid_resolution_m),
                              det)
        f = mission_false(s, det, grid)
        print(f"seed {seed}: {f}")
        false_obstacles += f.obstacles
        false_cells += f.concave_cells
        largest = max(largest, f.largest_concave_blob)
        for t in s.truth:
            if in_view(s, t):
                seen += 1
                found += matches(det, t) and marked(grid, t)
    print(f"{len(SEEDS)} mission sweeps: {false_obstacles} false obstacles, {false_cells} false concave cells "
          f"(largest blob {largest}); in view within 3 m marked: {found}/{seen}")
    assert false_obstacles <= 1
    assert largest <= 3 and false_cells <= 4
    # Not by marking nothing: the true rocks and craters in view are marked, centre within 100 mm.
    assert seen >= 15 and found >= seen - 1


def test_mission_false_counts_a_crater_where_there_is_none(scenes: list[Scene]) -> None:
    # The counter itself: a true crater moved 1 m away makes its detection false.
    from dataclasses import replace

    s = next(sc for sc in scenes if any(t.kind == "crater" and in_view(sc, t) for t in sc.truth))
    det = detect_sweep(s.sweep, s.config.perception, s.region)
    grid = mark_detection(arena_grid(ArenaMap.from_config(s.config.arena), 0.05), det)
    moved = replace(s, truth=tuple(replace(t, y_m=t.y_m + 1.0) if t.kind == "crater" else t for t in s.truth))
    f = mission_false(moved, det, grid)
    assert f.concave_cells > 10 and f.obstacles >= 1


def test_far_shallow_craters_hidden_in_their_bowl_are_found() -> None:
    # Layouts 5, 22 and 24: craters 52-96 mm deep at 2.7-2.9 m. From 0.35 m their inside is a
    # hole in the returns; only the top of the far wall shows, 19-28 mm below the undisturbed
    # ground (under crater_min_depth_m against the fitted ground). The hidden-bowl cue finds them.
    from marted.bench.perception_scenes import layout_scene

    for seed in (5, 22, 24):
        s = layout_scene(seed)
        pc = s.config.perception
        craters = [t for t in s.truth if t.kind == "crater" and in_view(s, t)]
        det = detect_sweep(s.sweep, pc, s.region)
        grid = mark_detection(arena_grid(ArenaMap.from_config(s.config.arena), 0.05), det)
        assert all(matches(det, t) and marked(grid, t) for t in craters), (seed, det.craters)
        assert mission_false(s, det, grid).concave_cells == 0
        # Without the cue at least one of them is lost.
        blind = s.config.with_updates(perception={"bowl_edge_cells": 0}).perception
        det = detect_sweep(s.sweep, blind, s.region)
        assert not all(matches(det, t) for t in craters), seed


def test_bearing_sectors_are_monotonic_around_the_sensor() -> None:
    import math

    from marted.perception.shadows import bearing_bin

    bins = [bearing_bin(math.cos(a), math.sin(a), 720) for a in
            [math.radians(d) for d in range(0, 360, 5)]]
    assert bins == sorted(bins) and bins[0] == 0 and bins[-1] >= 700
    assert bearing_bin(0.0, 0.0, 720) == 0
