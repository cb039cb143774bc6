"""The RMC mission state machine.

zero the gyro -> initial localization (start-zone symmetry breaking) -> face the obstacle area
-> sweep -> plan to the mining area -> drive the waypoints (relocalizing at each, sweeping again
and replanning as new ground comes into view) -> dig -> plan and drive back -> dump at the bin
-> repeat while the 10-minute budget still leaves time to come back.

Any fault (stale IMU, lost LIDAR, CAN fault, operator pause or e-stop) interrupts the current
primitive with :class:`marted.faults.MissionFault`: the drive is already at zero (the drive task
sends zero while a fault is active); the mission waits in ``safe_stop`` until the fault clears,
recovers (zeroes the gyro again after an IMU fault, relocalizes) and runs the step again from
where the rover is. A fault during the recovery is one more safe stop. An e-stop is final.

One rule supervises it all (:meth:`Mission.run`): whatever is raised ends in a defined state
with the wheels stopped and the reason in :class:`MissionResult` (``aborted`` for a mission that
cannot go on, ``failed`` for an error the mission did not expect); nothing escapes.

No path is handled in the travel itself: other dig or dump points first, then backing up along
the way just driven to a place where the rover can turn, a new sweep there and a new plan;
only when none of that finds a way does the mission abort (see :meth:`Mission._travel`).
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

import structlog

from marted.attitude.zeroing import ZeroingError
from marted.config import Config
from marted.faults import MissionFault
from marted.planning.planner import PlanResult
from marted.primitives import Primitives

log = structlog.get_logger(__name__)


@dataclass
class MissionResult:
    cycles: int = 0
    regolith_kg: float = 0.0
    mission_s: float = 0.0
    ended: str = ""
    states: list[tuple[float, str]] = field(default_factory=list)
    safe_stops: list[tuple[float, str]] = field(default_factory=list)
    recoveries: int = 0
    # An error the mission did not expect ended it (a defect): the service exits non-zero.
    failed: bool = False


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def _turn_clearance_m(cfg: Config) -> float:
    """How far from a wall the rover stops to turn in place: its half-diagonal and 0.1 m."""
    r = cfg.rover
    return 0.5 * math.hypot(r.length_m, r.width_m) + 0.1


def dig_candidates(cfg: Config) -> list[tuple[float, float]]:
    """Where to dig, best first: the middle of the mining area, then a ring of points around it.

    All keep a turn-in-place clearance from the walls; the others serve when obstacles (true
    or falsely detected) close the way to the first (goal enclosed or blocked).
    """
    a = cfg.arena
    turn_r = _turn_clearance_m(cfg)
    x_mid = a.obstacle_zone_end_m + 0.5 * (a.length_m - a.obstacle_zone_end_m)
    y_mid = 0.5 * a.width_m
    dx = min(0.6, 0.5 * (a.length_m - a.obstacle_zone_end_m) - turn_r)
    dy = min(0.7, 0.5 * a.width_m - turn_r)
    points = [(x_mid, y_mid)]
    if dx > 0.0 and dy > 0.0:
        for ox, oy in ((-dx, 0.0), (0.0, -dy), (0.0, dy), (-dx, -dy), (-dx, dy), (dx, 0.0), (dx, -dy), (dx, dy)):
            points.append((x_mid + ox, y_mid + oy))
    return points


def dump_candidates(cfg: Config) -> list[tuple[float, float]]:
    """Where to dump (facing the bin at the starting-end wall, yaw pi), best first.

    The rover's back end stays clear of the wall by the turn clearance; off-centre points keep
    the rover's whole width in front of the bin.
    """
    a, r = cfg.arena, cfg.rover
    turn_r = _turn_clearance_m(cfg)
    lo = max(a.bin.y_min_m + 0.5 * r.width_m, turn_r)
    hi = min(a.bin.y_max_m - 0.5 * r.width_m, a.width_m - turn_r)
    mid = min(max(0.5 * (a.bin.y_min_m + a.bin.y_max_m), lo), hi) if hi >= lo else 0.5 * a.width_m
    points = [(turn_r, mid)]
    if hi > lo:
        points += [(turn_r, lo + 0.25 * (hi - lo)), (turn_r, lo + 0.75 * (hi - lo))]
    return points


class MissionAborted(Exception):
    """The mission cannot go on (e-stop, abort, or a fault that never cleared)."""


class Mission:
    # How far apart sweeps are taken while crossing the obstacle area: a sweep covers about 3 m.
    SWEEP_SPACING_M = 1.2
    # A leg heading further than this from the last sweep's heading needs a sweep of its own.
    SWEEP_SECTOR_RAD = math.radians(30.0)
    MAX_FIX_ATTEMPTS = 4
    # No path: how often one travel may back up to a place to turn and plan again.
    MAX_NO_PATH_RECOVERIES = 5
    # No path: how far the rover drives toward the goal for a nearer look, and the side step of
    # the candidate points.
    APPROACH_M = 1.0
    APPROACH_STEP_M = 0.4
    MAX_BACKUP_M = 1.2
    BACKUP_STEP_M = 0.05
    # Reverse legs only when the rover already faces along them this closely (no spin first).
    BACKUP_ALIGN_RAD = math.radians(10.0)
    FAULT_RECOVERY_TIMEOUT_S = 60.0
    # Faults in a row without a step completing between them before the mission gives up.
    MAX_RECOVERIES_IN_A_ROW = 8

    def __init__(self, rover: Primitives) -> None:
        self.d = rover
        self.cfg = rover.config
        self.result = MissionResult()
        self.t0_s = 0.0
        self.aborted = False
        self.dig_points = dig_candidates(self.cfg)
        self.dump_points = dump_candidates(self.cfg)
        self.dump_yaw_rad = math.pi

    def state(self, name: str, detail: str = "") -> None:
        self.result.states.append((self.d.clock.now_s() - self.t0_s, name))
        self.d.set_state(name, detail)

    def elapsed_s(self) -> float:
        return self.d.clock.now_s() - self.t0_s

    def remaining_s(self) -> float:
        return self.cfg.mission.duration_s - self.elapsed_s()

    async def run(self) -> MissionResult:
        self.t0_s = self.d.clock.now_s()
        try:
            # The duration is a hard limit, also for the first cycle (which starts whatever its
            # length): at the deadline the current step is cancelled and the rover stops.
            async with asyncio.timeout(self.cfg.mission.duration_s):
                await self._cycles()
        except TimeoutError:
            state = self.d.state_name
            self._end(f"time budget used: stopped at {self.elapsed_s():.0f} s during {state}, "
                      f"{self.result.cycles} cycle(s) done", "stopped", f"time budget used during {state}")
            log.warning("mission_stopped_at_duration", duration_s=self.cfg.mission.duration_s, state=state,
                        cycles=self.result.cycles)
        except MissionAborted as err:
            self._end(f"aborted: {err}", "aborted", str(err))
        except asyncio.CancelledError:
            # The service stops the mission (SIGTERM, Ctrl-C): say so, then let the stop go on.
            self._end("interrupted", "interrupted", "stopped by the service")
            raise
        except Exception as err:  # the supervisor's rule: nothing escapes, every end has a reason
            log.error("mission_failed", error=f"{type(err).__name__}: {err}", state=self.d.state_name)
            self.result.failed = True
            self._end(f"failed: {type(err).__name__}: {err}", "failed", f"{type(err).__name__}: {err}")
        finally:
            self.d.halt()
        self.result.mission_s = self.elapsed_s()
        self.state("done", self.result.ended)
        return self.result

    async def _cycles(self) -> None:
        """The start, then dig-and-dump cycles while the remaining time holds another one."""
        await self._guarded(self._start)
        cycle_s = None
        while True:
            c0 = self.elapsed_s()
            needed = (cycle_s if cycle_s is not None else 0.0) + self.cfg.mission.return_reserve_s
            if self.result.cycles > 0 and self.remaining_s() < needed:
                self.result.ended = f"time budget: {self.remaining_s():.0f} s left, a cycle takes {cycle_s:.0f} s"
                break
            await self._guarded(self._to_mining)
            self.state("dig", f"{self.cfg.mission.dig_dwell_s:.0f} s")
            await self._guarded(lambda: self.d.wait(self.cfg.mission.dig_dwell_s))
            await self._guarded(self._to_bin)
            self.state("dump", f"{self.cfg.mission.dump_dwell_s:.0f} s")
            await self._guarded(lambda: self.d.wait(self.cfg.mission.dump_dwell_s))
            self.result.cycles += 1
            self.result.regolith_kg += self.cfg.rover.load_kg
            cycle_s = self.elapsed_s() - c0
            log.info("cycle_done", cycles=self.result.cycles, cycle_s=round(cycle_s, 1),
                     elapsed_s=round(self.elapsed_s(), 1))
            if self.remaining_s() <= 0:
                self.result.ended = "time budget used"
                break

    def _end(self, ended: str, state: str, detail: str) -> None:
        self.d.halt()
        self.result.ended = ended
        self.result.mission_s = self.elapsed_s()
        self.state(state, detail)

    def _final(self, fault: BaseException | None = None) -> None:
        """Raise :class:`MissionAborted` when the operator ended the run."""
        if self.d.estopped:
            raise MissionAborted("emergency stop") from fault
        if self.aborted or self.d.abort_requested:
            raise MissionAborted("aborted by operator") from fault

    async def _guarded(self, step: Callable[[], Awaitable[None]]) -> None:
        """Run a mission step; on a fault, stop safely, recover, and run it again from where the
        rover is. Faults during the recovery are safe stops too; only the operator, a fault that
        never clears, or ``MAX_RECOVERIES_IN_A_ROW`` end the mission."""
        in_a_row = 0
        while True:
            try:
                await step()
                return
            except MissionFault as fault:
                self._final(fault)
                needs_zero = any(k.startswith("imu") for k in fault.reasons)
                while True:
                    in_a_row += 1
                    if in_a_row > self.MAX_RECOVERIES_IN_A_ROW:
                        raise MissionAborted(f"{in_a_row - 1} faults in a row, last: {fault}") from fault
                    try:
                        await self._safe_stop(fault, needs_zero)
                        break
                    except MissionFault as again:
                        self._final(again)
                        fault = again
                        needs_zero = needs_zero or any(k.startswith("imu") for k in again.reasons)

    async def _safe_stop(self, fault: MissionFault, needs_zero: bool) -> None:
        """Wait with the wheels stopped until the fault clears (and the operator resumes), then
        recover; :class:`MissionFault` from the recovery goes back to :meth:`_guarded`."""
        self.state("safe_stop", str(fault))
        self.result.safe_stops.append((self.elapsed_s(), str(fault)))
        self.d.halt()
        t_end = self.d.clock.now_s() + self.FAULT_RECOVERY_TIMEOUT_S
        while True:
            await self.d.wait(0.25, check=False)
            self._final(fault)
            if not self.d.faults and not self.d.paused:
                break
            if self.d.clock.now_s() > t_end and self.d.faults:
                raise MissionAborted(f"fault did not clear in {self.FAULT_RECOVERY_TIMEOUT_S:.0f} s: {fault}")
        self.result.recoveries += 1
        self.state("recover", "fault cleared")
        # A detached IMU lost its integration: zero it again before trusting the attitude.
        if needs_zero:
            await self._zero()
        if self.d.tracking:
            await self._relocalize()

    async def _zero(self) -> None:
        """Zero the gyro; a rover that never keeps still for it ends the mission with the reason."""
        try:
            await self.d.zero_gyro()
        except ZeroingError as err:
            raise MissionAborted(str(err)) from err

    # ------------------------------------------------------------------ steps
    async def _start(self) -> None:
        self.state("zero_gyro")
        await self._zero()
        self.state("localize", "initial (start zone)")
        for attempt in range(self.MAX_FIX_ATTEMPTS):
            fix = await self.d.localize(initial=True)
            if fix.ok:
                break
            # Look again: dust or a passing glitch spoils single scans, not the next one.
            await self.d.wait(0.5)
            log.warning("initial_fix_retry", attempt=attempt + 1, reason=fix.reason)
        else:
            raise MissionAborted("no initial localization")

    async def _relocalize(self) -> None:
        fix = await self.d.localize(initial=False)
        if not fix.ok:
            log.warning("relocalize_failed", reason=fix.reason)

    async def _to_mining(self) -> None:
        self.state("face_obstacles")
        await self.d.turn_to(0.0)
        await self._relocalize()
        reached = await self._travel(self.dig_points, 0.0, sweep_ahead=True)
        self._prefer(self.dig_points, reached)

    async def _to_bin(self) -> None:
        self.state("face_start")
        await self.d.turn_to(math.pi)
        await self._relocalize()
        reached = await self._travel(self.dump_points, self.dump_yaw_rad, sweep_ahead=True)
        self._prefer(self.dump_points, reached)

    @staticmethod
    def _prefer(points: list[tuple[float, float]], reached: tuple[float, float]) -> None:
        """Try the goal reached last time first next time: its way is known."""
        points.remove(reached)
        points.insert(0, reached)

    def _in_obstacle_band(self, x_m: float) -> bool:
        a = self.cfg.arena
        return a.start_zone_end_m - 1.0 < x_m < a.obstacle_zone_end_m + 0.5

    async def _sweep_facing(self, heading_rad: float) -> tuple[float, float, float]:
        """Turn to a lattice heading near ``heading_rad`` and sweep; returns where and which way."""
        # Snapped to the planner's 45 deg headings, so a plan can start straight even where the
        # rover has no room to turn again.
        snapped = round(heading_rad / (math.pi / 4)) * (math.pi / 4)
        pose = self.d.pose()
        if self.d.can_turn_at(pose.x_m, pose.y_m):
            await self.d.turn_to(snapped)
        else:
            # No room to turn here: look where the rover faces (its next leg leaves straight),
            # back on the lattice if a small turn is clear.
            await self._snap_to_lattice()
            snapped = self.d.pose().yaw_rad
        self.state("sweep")
        await self.d.sweep()
        pose = self.d.pose()
        return pose.x_m, pose.y_m, snapped

    async def _snap_to_lattice(self) -> None:
        """Turn onto a 45 deg lattice heading where the Turn Grid forbids turning but the
        footprint swept by the small turn needed is clear.

        The planner's paths start on a lattice heading; a rover that stopped a few degrees off
        it where the Turn Grid is blocked would otherwise have no path at all.
        """
        pose = self.d.pose()
        step = math.pi / 4
        tol = math.radians(self.cfg.planning.align_tolerance_deg)
        nearest = round(pose.yaw_rad / step) * step
        if abs(_wrap(pose.yaw_rad - nearest)) <= tol or self.d.can_turn_at(pose.x_m, pose.y_m):
            return
        other = nearest + math.copysign(step, _wrap(pose.yaw_rad - nearest))
        for target in (nearest, other):
            if self.d.can_rotate(pose.x_m, pose.y_m, pose.yaw_rad, target):
                self.state("align", f"{math.degrees(_wrap(target - pose.yaw_rad)):+.0f} deg onto the lattice")
                await self.d.turn_to(target)
                return

    async def _plan_any(self, goals: list[tuple[float, float]], goal_yaw_rad: float
                        ) -> tuple[PlanResult, tuple[float, float]]:
        """Plan to the first goal that has a path; else the first goal's failure."""
        failed: tuple[PlanResult, tuple[float, float]] | None = None
        for goal in goals:
            self.state("plan", f"to ({goal[0]:.2f}, {goal[1]:.2f})")
            plan = await self.d.plan(goal, goal_yaw_rad)
            if plan.ok:
                return plan, goal
            failed = failed or (plan, goal)
        if failed is None:
            raise MissionAborted("no goal to plan to")
        return failed

    async def _travel(self, goals: list[tuple[float, float]], goal_yaw_rad: float,
                      sweep_ahead: bool) -> tuple[float, float]:
        """Sweep, plan, drive; sweep again and replan as the rover moves into ground not yet seen.

        A sweep sees about 3 m ahead within a few tens of degrees of its heading, so a leg
        that leaves that sector, or runs on for more than ``SWEEP_SPACING_M`` through the
        obstacle band, is cut short for a new sweep and a new plan (thesis 5: replanning
        when a new sweep changes the map). ``goals`` are alternatives, best first; returns
        the one reached.

        No path: first a second sweep from the same place (the map keeps each cell's nearest
        view, so a false mark that one sweep made goes when the next sees plain ground there),
        then a short drive toward the goal for a nearer look (:meth:`_approach`). Then a place
        to turn: a new sweep may have put the rover where it cannot turn in place
        any more, and the planner's paths turn only where there is room. The rover then backs
        up along the way it came (or straight back) to the nearest seen ground where it can
        turn, sweeps facing the goal from there and plans again; only with no such place, or
        after ``MAX_NO_PATH_RECOVERIES``, does it give up.
        """
        last_sweep: tuple[float, float, float] | None = None
        trail: list[tuple[float, float]] = []
        no_path = 0
        looked_again: set[tuple[float, float]] = set()
        goal_xy = goals[0]
        while True:
            pose = self.d.pose()
            if math.hypot(goal_xy[0] - pose.x_m, goal_xy[1] - pose.y_m) < 0.08:
                await self.d.turn_to(goal_yaw_rad)
                return goal_xy
            if sweep_ahead and self._in_obstacle_band(pose.x_m) and (
                    last_sweep is None
                    or math.hypot(pose.x_m - last_sweep[0], pose.y_m - last_sweep[1]) > 0.8 * self.SWEEP_SPACING_M):
                last_sweep = await self._sweep_facing(math.atan2(goal_xy[1] - pose.y_m, goal_xy[0] - pose.x_m))
            await self._snap_to_lattice()
            plan, goal_xy = await self._plan_any([goal_xy] + [g for g in goals if g != goal_xy], goal_yaw_rad)
            if not plan.ok:
                no_path += 1
                pose = self.d.pose()
                log.warning("no_path", x_m=round(pose.x_m, 3), y_m=round(pose.y_m, 3),
                            yaw_deg=round(math.degrees(pose.yaw_rad), 1), goal=goal_xy, reason=plan.reason)
                self.d.set_fault("planning", f"no path: {plan.reason}")
                self.d.clear_fault("planning")
                self.state("safe_stop", f"no path: {plan.reason}")
                self.result.safe_stops.append((self.elapsed_s(), f"no path: {plan.reason}"))
                if no_path > self.MAX_NO_PATH_RECOVERIES:
                    raise MissionAborted(f"no path to {goal_xy}: {plan.reason}")
                if (pose.x_m, pose.y_m) not in looked_again:
                    # A second look from here first: the map keeps the nearest view of each
                    # cell, so a mark one sweep made from noise goes when the next sees ground.
                    looked_again.add((pose.x_m, pose.y_m))
                    last_sweep = await self._sweep_facing(math.atan2(goal_xy[1] - pose.y_m, goal_xy[0] - pose.x_m))
                    continue
                if await self._approach(goal_xy, last_sweep, trail):
                    pose = self.d.pose()
                    last_sweep = await self._sweep_facing(math.atan2(goal_xy[1] - pose.y_m, goal_xy[0] - pose.x_m))
                    continue
                if not await self._back_up(trail):
                    raise MissionAborted(f"no path to {goal_xy}: {plan.reason}")
                pose = self.d.pose()
                last_sweep = await self._sweep_facing(math.atan2(goal_xy[1] - pose.y_m, goal_xy[0] - pose.x_m))
                continue
            if sweep_ahead and len(plan.waypoints) >= 2 and self._in_obstacle_band(pose.x_m):
                first = plan.waypoints[1]
                leg_heading = math.atan2(first.y_m - pose.y_m, first.x_m - pose.x_m)
                if last_sweep is not None and abs(_wrap(leg_heading - last_sweep[2])) > self.SWEEP_SECTOR_RAD \
                        and self.d.can_turn_at(pose.x_m, pose.y_m):
                    # The first leg heads where the last sweep did not look: look there first.
                    last_sweep = await self._sweep_facing(leg_heading)
                    continue
            outcome = await self._follow(plan, sweep_ahead, last_sweep, trail)
            if outcome == "arrived":
                await self.d.turn_to(goal_yaw_rad)
                await self._relocalize()
                pose = self.d.pose()
                if math.hypot(goal_xy[0] - pose.x_m, goal_xy[1] - pose.y_m) < 0.15:
                    return goal_xy

    async def _approach(self, goal_xy: tuple[float, float], last_sweep: tuple[float, float, float] | None,
                        trail: list[tuple[float, float]]) -> bool:
        """Drive up to ``APPROACH_M`` toward the goal over ground the map has free, for a nearer look.

        A low sensor sees the ground ever more obliquely with range (thesis 4.3), so what
        blocks the way a few metres off may be a crater seen too far away, or no crater at all;
        the map keeps the nearest view of each cell, and a sweep from closer settles it.
        Candidates: points ahead toward the goal, straight or to either side, nearest to
        the goal first; the first with a short plan of at most one turn is driven. False when
        none has one (or the rover stands next to the goal already).
        """
        pose = self.d.pose()
        dx, dy = goal_xy[0] - pose.x_m, goal_xy[1] - pose.y_m
        dist = math.hypot(dx, dy)
        if dist < 2.0 * self.APPROACH_STEP_M:
            return False
        ux, uy = dx / dist, dy / dist
        a = self.cfg.arena
        edge = _turn_clearance_m(self.cfg)
        candidates: list[tuple[float, float]] = []
        for ahead in (self.APPROACH_M, 0.7 * self.APPROACH_M, 0.4 * self.APPROACH_M):
            for side in (0.0, self.APPROACH_STEP_M, -self.APPROACH_STEP_M):
                x = pose.x_m + ahead * ux - side * uy
                y = pose.y_m + ahead * uy + side * ux
                # Only where the rover could turn: the Forward Grid keeps half the width clear
                # around a path, not the half-length in front of its end, and an approach ends
                # facing what blocks the way.
                if edge <= x <= a.length_m - edge and edge <= y <= a.width_m - edge and self.d.can_turn_at(x, y):
                    candidates.append((x, y))
        candidates.sort(key=lambda p: math.hypot(goal_xy[0] - p[0], goal_xy[1] - p[1]))
        for point in candidates:
            plan = await self.d.plan(point, None)
            if plan.ok and plan.turns <= 1 and plan.length_m <= 1.5 * self.APPROACH_M:
                self.state("approach", f"to ({point[0]:.2f}, {point[1]:.2f}) for a nearer look")
                await self._follow(plan, True, last_sweep, trail)
                return True
        return False

    async def _back_up(self, trail: list[tuple[float, float]]) -> bool:
        """Reverse to the nearest place where the rover can turn; False if there is none.

        Candidates, each a straight reverse leg checked on the map's tier-1 Forward Grid: back
        along the last leg driven (``trail``: where each leg started, oldest first) while the
        rover still faces along it, and straight back along its current heading, where
        unknown cells count as obstacles (the LIDAR looks the other way).
        """
        pose = self.d.pose()
        here = (pose.x_m, pose.y_m)
        if self.d.can_turn_at(*here):
            # Room to turn already: the planner had every heading here and found no way.
            return False
        back = _wrap(pose.yaw_rad + math.pi)
        # (end, whether the leg retraces the last leg driven): ground the rover has just driven
        # over is clear for it, whatever later sweeps marked as hidden there.
        ends: list[tuple[tuple[float, float], bool]] = []
        for x, y in reversed(trail):
            if math.hypot(x - here[0], y - here[1]) > 0.1:
                ends.append(((x, y), True))
                break
        ends.append(((here[0] + self.MAX_BACKUP_M * math.cos(back),
                      here[1] + self.MAX_BACKUP_M * math.sin(back)), False))
        for end, driven in ends:
            dx, dy = end[0] - here[0], end[1] - here[1]
            length = math.hypot(dx, dy)
            # The follower backs without a turn in place only when it already faces along the leg.
            if abs(_wrap(math.atan2(dy, dx) - back)) > self.BACKUP_ALIGN_RAD:
                continue
            d_m = self.BACKUP_STEP_M
            while d_m <= length + 1e-9:
                point = (here[0] + dx * d_m / length, here[1] + dy * d_m / length)
                if not self.d.can_back_along(here, point, seen_only=not driven):
                    break
                # A turn as the planner would turn there (hidden ground at its cost, not blocked):
                # the whole way back is on seen ground, the turn circle mostly too.
                if self.d.can_turn_at(*point):
                    # A little further where that is still clear: the turn circle's edge is
                    # no place to stop with a few centimetres of odometry drift.
                    further = (here[0] + dx * (d_m + 0.1) / length, here[1] + dy * (d_m + 0.1) / length)
                    if d_m + 0.1 <= length and self.d.can_back_along(here, further, seen_only=not driven) \
                            and self.d.can_turn_at(*further):
                        point, d_m = further, d_m + 0.1
                    self.state("back_up", f"{d_m:.2f} m to ({point[0]:.2f}, {point[1]:.2f})")
                    await self.d.drive_leg(here, point, reverse=True)
                    await self._relocalize()
                    return True
                d_m += self.BACKUP_STEP_M
        log.warning("no_place_to_turn", x_m=round(here[0], 3), y_m=round(here[1], 3))
        return False

    async def _follow(self, plan: PlanResult, sweep_ahead: bool,
                      last_sweep: tuple[float, float, float] | None,
                      trail: list[tuple[float, float]]) -> str:
        """Drive the plan's legs, relocalizing at each waypoint; "replan" when a new sweep is due."""
        self.state("drive", f"{len(plan.waypoints) - 1} legs, tier {plan.tier}")
        wps = plan.waypoints
        for i in range(1, len(wps)):
            pose = self.d.pose()
            target = (wps[i].x_m, wps[i].y_m)
            cut = False
            dx, dy = target[0] - pose.x_m, target[1] - pose.y_m
            length = math.hypot(dx, dy)
            if sweep_ahead and last_sweep is not None and length > 1e-6:
                covered = self.SWEEP_SPACING_M - math.hypot(pose.x_m - last_sweep[0], pose.y_m - last_sweep[1])
                mid_x = pose.x_m + dx * min(1.0, max(covered, 0.0) / length)
                in_band = self._in_obstacle_band(min(mid_x, target[0]) + 0.01)
                if in_band and i > 1 and covered <= 0.2 and length > covered + 0.05:
                    # This leg starts where the last sweep saw little: replan from this
                    # waypoint, which sweeps first.
                    return "replan"
                if in_band and length > covered + 0.05:
                    # Stop where the leg leaves the ground the last sweep covered well, at a
                    # place where the rover can turn to sweep (back along the leg if need be);
                    # with no such place, at the edge of the covered ground all the same: the
                    # next sweep then looks straight ahead (a leg is never driven on through
                    # ground no sweep has seen).
                    d_m = covered
                    while d_m > 0.2 and not self.d.can_turn_at(pose.x_m + dx * d_m / length,
                                                               pose.y_m + dy * d_m / length):
                        d_m -= 0.05
                    if d_m <= 0.2:
                        d_m = max(covered, 0.05)
                    target = (pose.x_m + dx * d_m / length, pose.y_m + dy * d_m / length)
                    cut = True
            trail.append((pose.x_m, pose.y_m))
            await self.d.drive_leg((pose.x_m, pose.y_m), target)
            await self._relocalize()
            if cut:
                return "replan"
            if self._attitude_needs_recalibration():
                self.state("recalibrate")
                try:
                    await self.d.zero_gyro()
                except ZeroingError as err:
                    # The attitude so far stays in use: a stop to recalibrate is not a fault.
                    log.warning("recalibration_skipped", reason=str(err))
        return "arrived"

    def _attitude_needs_recalibration(self) -> bool:
        att = self.d.attitude
        limit = math.radians(self.cfg.mission.recalibrate_tilt_sigma_deg)
        return att is not None and att.tilt_sigma_rad > limit
