"""The RMC mission state machine.

zero the gyro -> initial localization (start-zone symmetry breaking) -> face the obstacle area
-> sweep -> plan to the mining area -> drive the waypoints (relocalizing at each, sweeping again
and replanning as new ground comes into view) -> dig -> plan and drive back -> dump at the bin
-> repeat while the 10-minute budget still leaves time to come back.

Any fault (stale IMU, lost LIDAR, CAN fault, no path, operator pause or e-stop) interrupts the
current primitive with :class:`marted.daemon.MissionFault`: the drive is already at zero (the
drive task sends zero while a fault is active); the mission waits in ``safe_stop`` until the
fault clears, relocalizes and resumes the leg it was on. An e-stop is final for the run.
"""

from __future__ import annotations

import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

import structlog

from marted.daemon import Daemon, MissionFault
from marted.planning.planner import PlanResult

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


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class MissionAborted(Exception):
    """The mission cannot go on (e-stop, abort, or a fault that never cleared)."""


class Mission:
    # How far apart sweeps are taken while crossing the obstacle area: a sweep covers about 3 m.
    SWEEP_SPACING_M = 1.2
    MAX_FIX_ATTEMPTS = 4
    FAULT_RECOVERY_TIMEOUT_S = 60.0

    def __init__(self, daemon: Daemon) -> None:
        self.d = daemon
        self.cfg = daemon.config
        self.result = MissionResult()
        self.t0_s = 0.0
        self.aborted = False
        a, r = self.cfg.arena, self.cfg.rover
        # Where to dig and where to dump: inside the mining area, and facing the bin at the
        # starting-end wall with the rover's back end clear of the wall.
        self.dig_xy = (a.obstacle_zone_end_m + 0.5 * (a.length_m - a.obstacle_zone_end_m), 0.5 * a.width_m)
        bin_y = 0.5 * (a.bin.y_min_m + a.bin.y_max_m)
        turn_r = 0.5 * math.hypot(r.length_m, r.width_m) + 0.1
        self.dump_xy = (turn_r, min(max(bin_y, turn_r), a.width_m - turn_r))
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
        except MissionAborted as err:
            self.result.ended = f"aborted: {err}"
            self.state("aborted", str(err))
        finally:
            self.d.leg = None
        self.result.mission_s = self.elapsed_s()
        self.state("done", self.result.ended)
        return self.result

    async def _guarded(self, step: Callable[[], Awaitable[None]]) -> None:
        """Run a mission step; on a fault, stop safely, wait for recovery, and run it again."""
        while True:
            try:
                await step()
                return
            except MissionFault as fault:
                if self.d.estopped:
                    raise MissionAborted("emergency stop") from fault
                if self.aborted:
                    raise MissionAborted("aborted by operator") from fault
                await self._safe_stop(fault)

    async def _safe_stop(self, fault: MissionFault) -> None:
        self.state("safe_stop", str(fault))
        self.result.safe_stops.append((self.elapsed_s(), str(fault)))
        self.d.leg = None
        t_end = self.d.clock.now_s() + self.FAULT_RECOVERY_TIMEOUT_S
        while True:
            await self.d.wait(0.25, check=False)
            if self.d.estopped:
                raise MissionAborted("emergency stop")
            if self.aborted:
                raise MissionAborted("aborted by operator")
            if not self.d.faults and not self.d.paused:
                break
            if self.d.clock.now_s() > t_end and self.d.faults:
                raise MissionAborted(f"fault did not clear in {self.FAULT_RECOVERY_TIMEOUT_S:.0f} s: {fault}")
        self.result.recoveries += 1
        self.state("recover", "fault cleared")
        # A detached IMU lost its integration: zero it again before trusting the attitude.
        if any(k.startswith("imu") for k in fault.reasons):
            await self.d.zero_gyro()
        if self.d.tracker.state is not None:
            await self._relocalize()

    # ------------------------------------------------------------------ steps
    async def _start(self) -> None:
        self.state("zero_gyro")
        await self.d.zero_gyro()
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
        await self._travel(self.dig_xy, 0.0, sweep_ahead=True)

    async def _to_bin(self) -> None:
        self.state("face_start")
        await self.d.turn_to(math.pi)
        await self._relocalize()
        await self._travel(self.dump_xy, self.dump_yaw_rad, sweep_ahead=True)

    def _in_obstacle_band(self, x_m: float) -> bool:
        a = self.cfg.arena
        return a.start_zone_end_m - 1.0 < x_m < a.obstacle_zone_end_m + 0.5

    async def _sweep_facing(self, heading_rad: float) -> tuple[float, float, float]:
        """Turn to a lattice heading near ``heading_rad`` and sweep; returns where and which way."""
        # Snapped to the planner's 45 deg headings, so a plan can start straight even where the
        # rover has no room to turn again.
        snapped = round(heading_rad / (math.pi / 4)) * (math.pi / 4)
        await self.d.turn_to(snapped)
        self.state("sweep")
        await self.d.sweep()
        pose = self.d.pose()
        return pose.x_m, pose.y_m, snapped

    async def _travel(self, goal_xy: tuple[float, float], goal_yaw_rad: float, sweep_ahead: bool) -> None:
        """Sweep, plan, drive; sweep again and replan as the rover moves into ground not yet seen.

        A sweep sees about 3 m ahead within a few tens of degrees of its heading, so a leg
        that leaves that sector, or runs on for more than ``SWEEP_SPACING_M`` through the
        obstacle band, is cut short for a new sweep and a new plan (thesis 5: replanning
        when a new sweep changes the map).
        """
        last_sweep: tuple[float, float, float] | None = None
        no_path = 0
        while True:
            pose = self.d.pose()
            if math.hypot(goal_xy[0] - pose.x_m, goal_xy[1] - pose.y_m) < 0.08:
                await self.d.turn_to(goal_yaw_rad)
                return
            if sweep_ahead and self._in_obstacle_band(pose.x_m) and (
                    last_sweep is None
                    or math.hypot(pose.x_m - last_sweep[0], pose.y_m - last_sweep[1]) > 0.8 * self.SWEEP_SPACING_M):
                last_sweep = await self._sweep_facing(math.atan2(goal_xy[1] - pose.y_m, goal_xy[0] - pose.x_m))
            self.state("plan", f"to ({goal_xy[0]:.2f}, {goal_xy[1]:.2f})")
            plan = await self.d.plan(goal_xy, goal_yaw_rad)
            if not plan.ok:
                no_path += 1
                self.d.set_fault("planning", f"no path: {plan.reason}")
                self.d.clear_fault("planning")
                if no_path >= 3:
                    raise MissionAborted(f"no path to {goal_xy}: {plan.reason}")
                # Look again from here: the map may hold a false obstacle.
                self.state("safe_stop", f"no path: {plan.reason}")
                self.result.safe_stops.append((self.elapsed_s(), f"no path: {plan.reason}"))
                await self.d.sweep()
                continue
            no_path = 0
            if sweep_ahead and len(plan.waypoints) >= 2 and self._in_obstacle_band(pose.x_m):
                first = plan.waypoints[1]
                leg_heading = math.atan2(first.y_m - pose.y_m, first.x_m - pose.x_m)
                if last_sweep is not None and abs(_wrap(leg_heading - last_sweep[2])) > math.radians(30):
                    # The first leg heads where the last sweep did not look: look there first.
                    last_sweep = await self._sweep_facing(leg_heading)
                    continue
            outcome = await self._follow(plan, sweep_ahead, last_sweep)
            if outcome == "arrived":
                await self.d.turn_to(goal_yaw_rad)
                await self._relocalize()
                pose = self.d.pose()
                if math.hypot(goal_xy[0] - pose.x_m, goal_xy[1] - pose.y_m) < 0.15:
                    return

    async def _follow(self, plan: PlanResult, sweep_ahead: bool,
                      last_sweep: tuple[float, float, float] | None) -> str:
        """Drive the plan's legs, relocalizing at each waypoint; "replan" when a new sweep is due."""
        self.state("drive", f"{len(plan.waypoints) - 1} legs, tier {plan.tier}")
        wps = plan.waypoints
        for i in range(1, len(wps)):
            pose = self.d.pose()
            target = (wps[i].x_m, wps[i].y_m)
            cut = False
            if sweep_ahead and last_sweep is not None:
                # Stop where the leg leaves the ground the last sweep covered well.
                dx, dy = target[0] - pose.x_m, target[1] - pose.y_m
                length = math.hypot(dx, dy)
                covered = self.SWEEP_SPACING_M - math.hypot(pose.x_m - last_sweep[0], pose.y_m - last_sweep[1])
                mid_x = pose.x_m + dx * min(1.0, max(covered, 0.0) / max(length, 1e-9))
                if length > covered + 0.05 and self._in_obstacle_band(min(mid_x, target[0]) + 0.01) \
                        and covered > 0.2:
                    # Cut where the rover can turn to sweep (back along the leg if need be).
                    d_m = covered
                    while d_m > 0.2 and not self.d.can_turn_at(pose.x_m + dx * d_m / length,
                                                               pose.y_m + dy * d_m / length):
                        d_m -= 0.05
                    if d_m > 0.2:
                        target = (pose.x_m + dx * d_m / length, pose.y_m + dy * d_m / length)
                        cut = True
            await self.d.drive_leg((pose.x_m, pose.y_m), target)
            await self._relocalize()
            if cut:
                return "replan"
            if self._attitude_needs_recalibration():
                self.state("recalibrate")
                await self.d.zero_gyro()
        return "arrived"

    def _attitude_needs_recalibration(self) -> bool:
        att = self.d.attitude
        limit = math.radians(self.cfg.mission.recalibrate_tilt_sigma_deg)
        return att is not None and att.tilt_sigma_rad > limit
