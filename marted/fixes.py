"""LIDAR fixes for the mission: standing still, and from scans taken on the move (thesis 3.2).

A scan taken while driving is a delayed measurement: its prior and its correction are the tracked
pose at the scan's own time (:meth:`marted.estimator.Estimator.body_at`), the correction then
moves the track now. It also carries the motion over the uncertainty of its time against the
track (:meth:`~marted.estimator.Estimator.timing_cov`) and is deskewed with the body's motion
(``localization.deskew``). While a leg is driven a fix is taken
every ``mission.moving_fix_interval_s`` from level scans, so legs end without a stop to fix.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import structlog

from marted import topics
from marted.geometry import LIDAR_STEPS_PER_REV
from marted.localization.matching import Fix
from marted.localization.tracker import body_from_sensor
from marted.messages import LidarScan, Pose2D

if TYPE_CHECKING:
    from marted.primitives import Primitives
    from marted.steps import Leg

log = structlog.get_logger(__name__)



async def fix_from_scan(self: Primitives, scan: LidarScan, *, initial: bool, moving: bool) -> Fix:
    """Fix the pose from ``scan``; ``moving``: taken on the move, so the prior and the
    correction are the tracked pose at the scan's own time (a delayed measurement)."""
    at = self.core.body_at(scan.t_s) if moving else None
    hint, prior = (None, None) if initial else self.core.tracked_inputs(at)
    motion = self.core.scan_motion(scan) if moving and self.config.localization.deskew else None
    fix = await self.offload(lambda: self.core.localize(scan, initial=initial, yaw_hint_rad=hint, prior=prior,
                                                        motion=motion))
    if not fix.ok:
        log.warning("no_fix", reason=fix.reason, moving=moving)
        return fix
    self.metrics.fixes += 1
    self.metrics.moving_fixes += int(moving)
    before = self.core.pose()
    # The steps of a scan are measured one after another over 1081 of the 1440 steps of a turn:
    # a scan not deskewed spreads its pose over that time.
    sweep_s = scan.scan_period_s * len(scan.ranges_m) / LIDAR_STEPS_PER_REV if moving and motion is None else 0.0
    decision = self.core.apply_fix(fix, self.clock.now_s(), initial=initial, at=at, sweep_s=sweep_s)
    if not decision.accepted:
        self.metrics.fixes_rejected += 1
        log.warning("fix_rejected", reason=decision.reason, moving=moving)
    else:
        self.last_fix_t_s = scan.t_s
    after = self.core.pose()
    z, cov = body_from_sensor(fix, self.core.tracker.lidar_forward_m)
    body = Pose2D(scan.t_s, float(z[0]), float(z[1]), float(z[2]), cov)
    self.bus.publish(topics.FIX, topics.FixEvent(scan, fix, body, initial, decision.accepted, decision.reason,
                                                 after, motion))
    log.info("fix", x_m=round(fix.x_m, 3), y_m=round(fix.y_m, 3), yaw_deg=round(math.degrees(fix.yaw_rad), 2),
             accepted=decision.accepted, moving=moving, moved_m=None if before is None or after is None else
             round(math.hypot(after.x_m - before.x_m, after.y_m - before.y_m), 3))
    return fix


async def fixes_on_the_move(self: Primitives, leg: Leg) -> None:
    """Fix the pose every ``mission.moving_fix_interval_s`` while ``leg`` is driven (a leg
    then needs no stop to relocalize at its end). Only level scans: a sweep tilts the plane."""
    interval_s = self.config.mission.moving_fix_interval_s
    while not leg.done.is_set():
        await self.wait(max(interval_s - self.fix_age_s, 0.05))
        if leg.done.is_set() or not self.level_intended or self.fix_age_s < interval_s:
            continue
        scan = (await self.take_scans(1))[0]
        if leg.done.is_set():
            return
        await fix_from_scan(self, scan, initial=False, moving=True)
