"""Travel across the arena: sweep, plan, follow the legs, and get out of a no-path corner.

The mission asks :meth:`Travel.travel` to reach one of its goals. Crossing the obstacle area
the rover sweeps every ``mission.sweep_spacing_m`` and before a leg that heads where no sweep
looked; it relocalizes after every leg (thesis 3.2) and replans when new ground comes into view.
With no path in any tier (thesis 5), it drives toward the goal for a nearer look, or backs up
along ground it has seen or driven to a place where it can turn, and plans again.
"""

from __future__ import annotations

import itertools
import math
from typing import TYPE_CHECKING

import structlog

from marted.attitude.zeroing import ZeroingError
from marted.config import Config
from marted.control import corner
from marted.faults import MissionAborted
from marted.geometry import wrap_pi as _wrap
from marted.messages import Waypoint
from marted.planning.planner import PlanResult

if TYPE_CHECKING:
    from marted.mission import Mission

log = structlog.get_logger(__name__)


def turn_clearance_m(cfg: Config) -> float:
    """How far from a wall the rover stops to turn in place: its half-diagonal and 0.1 m."""
    r = cfg.rover
    return 0.5 * math.hypot(r.length_m, r.width_m) + 0.1


class Travel:
    """The mission's travel steps (a part of :class:`marted.mission.Mission`)."""

    def __init__(self, mission: Mission) -> None:
        self.m = mission
        self.d = mission.d
        self.cfg = mission.cfg
        self.mc = mission.mc

    def in_obstacle_band(self, x_m: float) -> bool:
        a = self.cfg.arena
        return a.start_zone_end_m - 1.0 < x_m < a.obstacle_zone_end_m + 0.5

    async def sweep_facing(self, heading_rad: float) -> tuple[float, float, float]:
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
            await self.snap_to_lattice()
            snapped = self.d.pose().yaw_rad
        self.m.state("sweep")
        await self.d.sweep()
        pose = self.d.pose()
        return pose.x_m, pose.y_m, snapped

    async def snap_to_lattice(self) -> None:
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
                self.m.state("align", f"{math.degrees(_wrap(target - pose.yaw_rad)):+.0f} deg onto the lattice")
                await self.d.turn_to(target)
                return

    async def plan_any(self, goals: list[tuple[float, float]], goal_yaw_rad: float
                        ) -> tuple[PlanResult, tuple[float, float]]:
        """Plan to the first goal that has a path; else the first goal's failure."""
        failed: tuple[PlanResult, tuple[float, float]] | None = None
        for goal in goals:
            self.m.state("plan", f"to ({goal[0]:.2f}, {goal[1]:.2f})")
            plan = await self.d.plan(goal, goal_yaw_rad)
            if plan.ok:
                return plan, goal
            failed = failed or (plan, goal)
        if failed is None:
            raise MissionAborted("no goal to plan to")
        return failed

    async def travel(self, goals: list[tuple[float, float]], goal_yaw_rad: float,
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
            await self.snap_to_lattice()
            plan, goal_xy = await self.plan_any([goal_xy] + [g for g in goals if g != goal_xy], goal_yaw_rad)
            known = sweep_ahead and plan.ok and self.route_known(plan)
            if sweep_ahead and not known and self.in_obstacle_band(pose.x_m) and (
                    last_sweep is None
                    or math.hypot(pose.x_m - last_sweep[0], pose.y_m - last_sweep[1]) > 0.8 * self.mc.sweep_spacing_m):
                last_sweep = await self.sweep_facing(math.atan2(goal_xy[1] - pose.y_m, goal_xy[0] - pose.x_m))
                await self.snap_to_lattice()
                plan, goal_xy = await self.plan_any([goal_xy] + [g for g in goals if g != goal_xy], goal_yaw_rad)
                known = plan.ok and self.route_known(plan)
            if not plan.ok:
                no_path += 1
                pose = self.d.pose()
                log.warning("no_path", x_m=round(pose.x_m, 3), y_m=round(pose.y_m, 3),
                            yaw_deg=round(math.degrees(pose.yaw_rad), 1), goal=goal_xy, reason=plan.reason)
                self.d.set_fault("planning", f"no path: {plan.reason}")
                self.d.clear_fault("planning")
                self.m.state("safe_stop", f"no path: {plan.reason}")
                self.m.result.safe_stops.append((self.m.elapsed_s(), f"no path: {plan.reason}"))
                if no_path > self.mc.max_no_path_recoveries:
                    raise MissionAborted(f"no path to {goal_xy}: {plan.reason}")
                if (pose.x_m, pose.y_m) not in looked_again:
                    # A second look from here first: the map keeps the nearest view of each
                    # cell, so a mark one sweep made from noise goes when the next sees ground.
                    looked_again.add((pose.x_m, pose.y_m))
                    last_sweep = await self.sweep_facing(math.atan2(goal_xy[1] - pose.y_m, goal_xy[0] - pose.x_m))
                    continue
                if await self.approach(goal_xy, last_sweep, trail):
                    pose = self.d.pose()
                    last_sweep = await self.sweep_facing(math.atan2(goal_xy[1] - pose.y_m, goal_xy[0] - pose.x_m))
                    continue
                if not await self.back_up(trail):
                    raise MissionAborted(f"no path to {goal_xy}: {plan.reason}")
                pose = self.d.pose()
                last_sweep = await self.sweep_facing(math.atan2(goal_xy[1] - pose.y_m, goal_xy[0] - pose.x_m))
                continue
            if sweep_ahead and not known and len(plan.waypoints) >= 2 and self.in_obstacle_band(pose.x_m):
                first = plan.waypoints[1]
                leg_heading = math.atan2(first.y_m - pose.y_m, first.x_m - pose.x_m)
                sector_rad = math.radians(self.mc.sweep_sector_deg)
                if last_sweep is not None and abs(_wrap(leg_heading - last_sweep[2])) > sector_rad \
                        and self.d.can_turn_at(pose.x_m, pose.y_m):
                    # The first leg heads where the last sweep did not look: look there first.
                    last_sweep = await self.sweep_facing(leg_heading)
                    continue
            outcome = await self.follow(plan, sweep_ahead and not known, last_sweep, trail)
            if outcome == "arrived":
                await self.d.turn_to(goal_yaw_rad)
                await self.m.relocalize(fresh_ok=True)
                pose = self.d.pose()
                if math.hypot(goal_xy[0] - pose.x_m, goal_xy[1] - pose.y_m) < 0.15:
                    return goal_xy

    def route_known(self, plan: PlanResult) -> bool:
        """Whether the map knows all the obstacle-band ground the plan's path covers: seen by a
        sweep from at most ``mission.known_view_m`` (the rover's half width and the planning
        margin to each side). Such a route needs no sweep: the field's rocks and craters stay
        where the map has them."""
        points = [(w.x_m, w.y_m) for w in plan.waypoints]
        if len(points) < 2:
            return True
        a, r = self.cfg.arena, self.cfg.rover
        half_m = 0.5 * r.width_m + self.cfg.planning.margin_m
        length = sum(math.hypot(q[0] - p[0], q[1] - p[1]) for p, q in itertools.pairwise(points))
        # The arena places its rocks and craters in the obstacle area only: one at its edge has
        # a part inside, which the map must know.
        band = (a.start_zone_end_m, a.obstacle_zone_end_m)
        return self.d.known_along_m(points, half_m, self.mc.known_view_m, band) >= length - 1e-6

    async def approach(self, goal_xy: tuple[float, float], last_sweep: tuple[float, float, float] | None,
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
        if dist < 2.0 * self.mc.approach_step_m:
            return False
        ux, uy = dx / dist, dy / dist
        a = self.cfg.arena
        edge = turn_clearance_m(self.cfg)
        candidates: list[tuple[float, float]] = []
        for ahead in (self.mc.approach_m, 0.7 * self.mc.approach_m, 0.4 * self.mc.approach_m):
            for side in (0.0, self.mc.approach_step_m, -self.mc.approach_step_m):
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
            if plan.ok and plan.turns <= 1 and plan.length_m <= 1.5 * self.mc.approach_m:
                self.m.state("approach", f"to ({point[0]:.2f}, {point[1]:.2f}) for a nearer look")
                await self.follow(plan, True, last_sweep, trail)
                return True
        return False

    async def back_up(self, trail: list[tuple[float, float]]) -> bool:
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
        ends.append(((here[0] + self.mc.max_backup_m * math.cos(back),
                      here[1] + self.mc.max_backup_m * math.sin(back)), False))
        for end, driven in ends:
            dx, dy = end[0] - here[0], end[1] - here[1]
            length = math.hypot(dx, dy)
            # The follower backs without a turn in place only when it already faces along the leg.
            if abs(_wrap(math.atan2(dy, dx) - back)) > math.radians(self.mc.backup_align_deg):
                continue
            d_m = self.mc.backup_step_m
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
                    self.m.state("back_up", f"{d_m:.2f} m to ({point[0]:.2f}, {point[1]:.2f})")
                    await self.d.drive_leg(here, point, reverse=True)
                    await self.m.relocalize(fresh_ok=True)
                    return True
                d_m += self.mc.backup_step_m
        log.warning("no_place_to_turn", x_m=round(here[0], 3), y_m=round(here[1], 3))
        return False

    async def follow(self, plan: PlanResult, sweep_ahead: bool,
                      last_sweep: tuple[float, float, float] | None,
                      trail: list[tuple[float, float]]) -> str:
        """Drive the plan's legs, relocalizing at each waypoint; "replan" when a new sweep is due."""
        self.m.state("drive", f"{len(plan.waypoints) - 1} legs, tier {plan.tier}")
        wps = plan.waypoints
        entered_moving = False
        for i in range(1, len(wps)):
            pose = self.d.pose()
            target = (wps[i].x_m, wps[i].y_m)
            cut = False
            dx, dy = target[0] - pose.x_m, target[1] - pose.y_m
            length = math.hypot(dx, dy)
            if sweep_ahead and last_sweep is not None and length > 1e-6:
                covered = self.mc.sweep_spacing_m - math.hypot(pose.x_m - last_sweep[0], pose.y_m - last_sweep[1])
                mid_x = pose.x_m + dx * min(1.0, max(covered, 0.0) / length)
                in_band = self.in_obstacle_band(min(mid_x, target[0]) + 0.01)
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
                    while d_m > 0.2 and not self.can_stop_at(pose.x_m + dx * d_m / length,
                                                             pose.y_m + dy * d_m / length, math.atan2(dy, dx)):
                        d_m -= 0.05
                    if d_m <= 0.2:
                        d_m = max(covered, 0.05)
                    target = (pose.x_m + dx * d_m / length, pose.y_m + dy * d_m / length)
                    cut = True
            trail.append((pose.x_m, pose.y_m))
            arc = (0.0, 0.0) if cut or sweep_ahead or i + 1 >= len(wps) else self.arc_at(wps[i - 1], wps[i], wps[i + 1])
            start = (wps[i - 1].x_m, wps[i - 1].y_m) if entered_moving else (pose.x_m, pose.y_m)
            await self.d.drive_leg(start, target, exit_speed_m_s=arc[0], handover_m=arc[1],
                                   entered_moving=entered_moving)
            entered_moving = arc[0] > 0.0
            if not entered_moving:
                await self.m.relocalize(fresh_ok=True)
            if cut:
                return "replan"
            if self.attitude_needs_recalibration():
                self.m.state("recalibrate")
                try:
                    await self.d.zero_gyro()
                except ZeroingError as err:
                    # The attitude so far stays in use: a stop to recalibrate is not a fault.
                    log.warning("recalibration_skipped", reason=str(err))
        return "arrived"

    def can_stop_at(self, x_m: float, y_m: float, heading_rad: float) -> bool:
        """Whether a leg cut here leaves a start the planner takes: the rover can turn in place
        here, or faces within the alignment tolerance of a 45 deg heading, or can snap onto the
        nearest one (:meth:`snap_to_lattice`). A smoothed leg runs off the lattice; stopped on
        it outside the Turn Grid no tier has a path."""
        if self.d.can_turn_at(x_m, y_m):
            return True
        nearest = round(heading_rad / (math.pi / 4)) * (math.pi / 4)
        if abs(_wrap(heading_rad - nearest)) <= math.radians(self.cfg.planning.align_tolerance_deg):
            return True
        return self.d.can_rotate(x_m, y_m, heading_rad, nearest)

    def arc_at(self, a: Waypoint, b: Waypoint, c: Waypoint) -> tuple[float, float]:
        """(speed, handover) to fly waypoint ``b`` as an arc from leg a-b onto leg b-c, or (0, 0)
        to stop and turn there: the turn is at most 45 deg, both legs are longer than the arc's
        tangent length, and every point of the arc is free in the tier-1 Forward Grid (the
        rover's half width and the margin clear of every obstacle), seen ground or not."""
        h1 = math.atan2(b.y_m - a.y_m, b.x_m - a.x_m)
        h2 = math.atan2(c.y_m - b.y_m, c.x_m - b.x_m)
        turn = _wrap(h2 - h1)
        speed, hand_m = corner(self.d.follow_params, turn, self.mc.arc_max_deviation_m)
        if speed <= 0.0 or hand_m <= 0.0:
            return 0.0, 0.0
        if min(math.hypot(b.x_m - a.x_m, b.y_m - a.y_m), math.hypot(c.x_m - b.x_m, c.y_m - b.y_m)) < 2.0 * hand_m:
            return 0.0, 0.0
        # The arc tangent to both legs: from hand_m before b to hand_m after it, centre inside.
        r_m = hand_m / math.tan(0.5 * abs(turn))
        p0 = (b.x_m - hand_m * math.cos(h1), b.y_m - hand_m * math.sin(h1))
        side = math.copysign(1.0, turn)
        cx, cy = p0[0] - side * r_m * math.sin(h1), p0[1] + side * r_m * math.cos(h1)
        n = max(2, math.ceil(abs(turn) * r_m / 0.02))
        points = []
        for k in range(n + 1):
            h = h1 + turn * k / n
            points.append((cx + side * r_m * math.sin(h), cy - side * r_m * math.cos(h)))
        for q0, q1 in itertools.pairwise(points):
            if not self.d.can_back_along(q0, q1, seen_only=False):
                return 0.0, 0.0
        return speed, hand_m

    def attitude_needs_recalibration(self) -> bool:
        att = self.d.attitude
        limit = math.radians(self.cfg.mission.recalibrate_tilt_sigma_deg)
        return att is not None and att.tilt_sigma_rad > limit
