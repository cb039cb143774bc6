"""No-path recoveries of the mission: onto the lattice by a small turn, planning from the next
cell, and a short drive toward the goal for a nearer look (the daemon on the simulated rover)."""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Awaitable, Callable
from dataclasses import replace
from typing import Any

from marted import clock
from marted.config import Config, load
from marted.daemon import Daemon
from marted.faults import MissionFault
from marted.geometry import wrap_pi
from marted.hal import open_devices
from marted.messages import Cell, Waypoint
from marted.mission import Mission
from marted.sim.backends import factories
from marted.sim.rig import SimRig


def _config() -> Config:
    return load("configs/sim.toml").with_updates(sim={"seed": 7, "terrain": {"rocks": 0, "craters": 0}})


def _scenario(body: Callable[[Daemon, Mission, SimRig], Awaitable[Any]],
              start_xy: tuple[float, float] = (1.6, 1.9)) -> Any:
    config = _config()

    async def main() -> Any:
        loop = asyncio.get_running_loop()
        clk = clock.LoopClock(loop)
        rig = SimRig.from_config(config, clk)
        d = Daemon(config, open_devices(config, clk, {"sim": factories(rig)}), clk)
        d.warm_up()
        await d.start()
        try:
            m = Mission(d.primitives)
            await d.primitives.zero_gyro()
            assert (await d.primitives.localize(initial=True)).ok
            p = d.primitives.pose()
            await d.primitives.drive_leg((p.x_m, p.y_m), start_xy)
            return await body(d, m, rig)
        finally:
            await d.stop()

    return clock.run(main(), virtual=True)


def _block(d: Daemon, x0_m: float, x1_m: float, y0_m: float, y1_m: float) -> None:
    cells = d.core.grid.cells.copy()
    r0, c0 = d.core.grid.cell_of(x0_m, y0_m)
    r1, c1 = d.core.grid.cell_of(x1_m, y1_m)
    cells[r0:r1 + 1, c0:c1 + 1] = Cell.CONVEX
    d.core.grid = replace(d.core.grid, cells=cells)


def test_back_up_reverses_to_a_place_to_turn_without_turning() -> None:
    # The rover driven to a known spot facing the obstacle area; a rock block 0.55 m ahead is
    # put into its map, inside the Turn Grid's reach (0.59 m) but clear of the Forward Grid: the
    # rover cannot turn there. Backing up must take it straight back, still facing +x, to a
    # place it can turn, without contact.
    async def body(d: Daemon, m: Mission, rig: SimRig) -> tuple[bool, bool, bool, float, float, float, int]:
        await d.primitives.turn_to(0.0)
        await d.primitives.localize(initial=False)
        p = d.primitives.pose()
        cells = d.core.base_grid.cells.copy()
        r, c = d.core.base_grid.cell_of(p.x_m + 0.55 + 0.05, p.y_m)
        cells[r - 1:r + 1, c - 1:c + 1] = Cell.CONVEX
        d.core.grid = replace(d.core.base_grid, cells=cells)
        before = rig.truth()
        could_turn = d.primitives.can_turn_at(p.x_m, p.y_m)
        moved = await m.travel.back_up([])
        after = d.primitives.pose()
        truth = rig.truth()
        return (could_turn, moved, d.primitives.can_turn_at(after.x_m, after.y_m), truth.x_m - before.x_m,
                truth.y_m - before.y_m, wrap_pi(truth.yaw_rad - before.yaw_rad), len(rig.collisions))

    could_turn, moved, can_turn_now, dx, dy, dyaw, collisions = _scenario(body, start_xy=(1.1, 1.9))
    assert not could_turn
    assert moved
    assert can_turn_now
    # Straight back: 0.1 m to leave the turn circle's reach, 0.1 m more for drift.
    assert -0.35 < dx < -0.05
    assert abs(dy) < 0.03
    assert abs(dyaw) < math.radians(3.0)
    assert collisions == 0


def test_a_small_turn_brings_the_rover_back_onto_the_lattice_where_it_cannot_spin() -> None:
    async def body(d: Daemon, m: Mission, rig: SimRig) -> tuple[bool, bool, float, float, int]:
        await d.primitives.turn_to(math.radians(12.0))
        p = d.primitives.pose()
        # A post 0.56 m to the left: inside the turn circle's reach, clear of a 12 deg turn back.
        _block(d, p.x_m - 0.02, p.x_m + 0.02, p.y_m + 0.58, p.y_m + 0.62)
        could_spin = d.primitives.can_turn_at(p.x_m, p.y_m)
        small_ok = d.primitives.can_rotate(p.x_m, p.y_m, p.yaw_rad, 0.0)
        await m.travel.snap_to_lattice()
        after = d.primitives.pose()
        return could_spin, small_ok, math.degrees(after.yaw_rad), math.hypot(after.x_m - p.x_m,
                                                                            after.y_m - p.y_m), len(rig.collisions)

    could_spin, small_ok, yaw_deg, moved_m, collisions = _scenario(body)
    assert not could_spin and small_ok
    assert abs(yaw_deg) < 3.0  # on the 0 deg lattice heading, within the follower's tolerance
    assert moved_m < 0.03 and collisions == 0


def test_a_blocked_turn_back_is_not_taken() -> None:
    async def body(d: Daemon, m: Mission, rig: SimRig) -> tuple[float, float]:
        await d.primitives.turn_to(math.radians(20.0))
        p = d.primitives.pose()
        # Posts at both corners' arcs: neither lattice heading (0 or 45 deg) is reachable.
        for yaw in (p.yaw_rad - math.radians(12), p.yaw_rad + math.radians(12)):
            cx = p.x_m + 0.5 * math.cos(yaw) - 0.32 * math.sin(yaw)
            cy = p.y_m + 0.5 * math.sin(yaw) + 0.32 * math.cos(yaw)
            _block(d, cx - 0.01, cx + 0.01, cy - 0.01, cy + 0.01)
            cx = p.x_m + 0.5 * math.cos(yaw) + 0.32 * math.sin(yaw)
            cy = p.y_m + 0.5 * math.sin(yaw) - 0.32 * math.cos(yaw)
            _block(d, cx - 0.01, cx + 0.01, cy - 0.01, cy + 0.01)
        await m.travel.snap_to_lattice()
        return math.degrees(p.yaw_rad), math.degrees(d.primitives.pose().yaw_rad)

    before_deg, after_deg = _scenario(body)
    assert abs(wrap_pi(math.radians(after_deg - before_deg))) < math.radians(1.0)


def test_no_path_from_the_own_cell_plans_from_the_next_one() -> None:
    async def body(d: Daemon, m: Mission, rig: SimRig) -> tuple[bool, bool, float, int]:
        await d.primitives.turn_to(math.radians(45.0))
        p = d.primitives.pose()
        r, c = d.core.grid.cell_of(p.x_m, p.y_m)
        base = d.core.grid
        # A ridge parallel to the rover's diagonal, on its left, placed so that the inflated
        # edge runs between its cell and the cell above: the diagonal move out of its own cell
        # cuts a blocked corner (and there is no room to turn), the cell beside it is clear.
        for s in range(4, 14):
            cells = base.cells.copy()
            for k in range(-12, 14):
                cells[r + k, c + k - s] = Cell.CONVEX
            d.core.grid = replace(base, cells=cells)
            maps = d.core.tier1_maps(False)
            f, t = maps.forward_free, maps.turn_free
            if f[r, c] and not f[r + 1, c] and f[r + 1, c + 1] and f[r, c + 1] and not t[r, c]:
                break
        else:
            raise AssertionError("no ridge offset gives the blocked-corner case")
        own = d.core.replanner.plan(d.core.grid, Waypoint(p.x_m, p.y_m, p.yaw_rad), (p.x_m + 1.5, p.y_m + 1.5), None)
        plan = await d.primitives.plan((p.x_m + 1.5, p.y_m + 1.5))
        start = plan.waypoints[0]
        return own.ok, plan.ok, math.hypot(start.x_m - p.x_m, start.y_m - p.y_m), own.expansions

    own_ok, ok, offset_m, own_expansions = _scenario(body)
    assert not own_ok and own_expansions <= 2
    assert ok
    assert 0.0 < offset_m <= 0.05 * math.sqrt(2) + 1e-9


def test_approach_drives_toward_the_goal_when_no_path_reaches_it() -> None:
    async def body(d: Daemon, m: Mission, rig: SimRig) -> tuple[bool, bool, float, int]:
        await d.primitives.turn_to(0.0)
        p = d.primitives.pose()
        _block(d, 3.6, 3.7, 0.0, 3.78)  # across the arena, 2 m ahead
        blocked = not (await d.primitives.plan((5.9, 1.9))).ok
        moved = await m.travel.approach((5.9, 1.9), (p.x_m, p.y_m, p.yaw_rad), [])
        after = d.primitives.pose()
        return blocked, moved, after.x_m - p.x_m, len(rig.collisions)

    blocked, moved, dx_m, collisions = _scenario(body)
    assert blocked and moved
    assert 0.3 < dx_m < 1.2  # toward the goal, no more than the approach distance
    assert collisions == 0


async def _estop_when(d: Daemon, state: str, step: Awaitable[Any]) -> tuple[float, bool]:
    """Run ``step`` and press e-stop the moment the mission enters ``state``: how long after the
    press the step ended, and whether it ended with the e-stop's fault."""
    pressed: list[float] = []
    entered = asyncio.Event()
    set_state = d.primitives.set_state

    def watch(name: str, detail: str = "") -> None:
        set_state(name, detail)
        if name == state:
            entered.set()

    d.primitives.set_state = watch  # type: ignore[method-assign]

    async def press() -> None:
        # The approach state passes at once into the drive it starts: press in what follows.
        await entered.wait()
        await asyncio.sleep(0.05)
        pressed.append(d.clock.now_s())
        d.estop()

    presser = asyncio.create_task(press())
    stopped = False
    try:
        await step
    except MissionFault as fault:
        stopped = "estop" in fault.reasons
    finally:
        presser.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await presser
    assert pressed, f"the step never entered {state}"
    return d.clock.now_s() - pressed[0], stopped


def test_estop_ends_back_up_align_and_approach_at_once() -> None:
    async def back_up(d: Daemon, m: Mission, rig: SimRig) -> tuple[float, bool]:
        await d.primitives.turn_to(0.0)
        p = d.primitives.pose()
        cells = d.core.base_grid.cells.copy()
        r, c = d.core.base_grid.cell_of(p.x_m + 0.6, p.y_m)
        cells[r - 1:r + 1, c - 1:c + 1] = Cell.CONVEX
        d.core.grid = replace(d.core.base_grid, cells=cells)
        return await _estop_when(d, "back_up", m.travel.back_up([]))

    async def align(d: Daemon, m: Mission, rig: SimRig) -> tuple[float, bool]:
        await d.primitives.turn_to(math.radians(12.0))
        p = d.primitives.pose()
        _block(d, p.x_m - 0.02, p.x_m + 0.02, p.y_m + 0.58, p.y_m + 0.62)
        return await _estop_when(d, "align", m.travel.snap_to_lattice())

    async def approach(d: Daemon, m: Mission, rig: SimRig) -> tuple[float, bool]:
        await d.primitives.turn_to(0.0)
        p = d.primitives.pose()
        _block(d, 3.6, 3.7, 0.0, 3.78)
        return await _estop_when(d, "approach", m.travel.approach((5.9, 1.9), (p.x_m, p.y_m, p.yaw_rad), []))

    for body, start in ((back_up, (1.1, 1.9)), (align, (1.6, 1.9)), (approach, (1.6, 1.9))):
        ended_s, stopped = _scenario(body, start_xy=start)
        assert stopped, body.__name__
        assert ended_s <= 0.1, (body.__name__, ended_s)
