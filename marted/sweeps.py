"""The obstacle sweep (thesis 4.2): stop, pitch the LIDAR through its offsets, detect, merge.

Each scan of the sweep carries the gimbal angles at its own time, so the servo lag does not
matter for assembly; the mission sweeps only where the map does not know the ground ahead.
"""

from __future__ import annotations

import asyncio
import math
from typing import TYPE_CHECKING

import structlog

from marted import topics
from marted.config import Config
from marted.perception.result import Detection, PerceptionError
from marted.perception.sweep import ground_range_pitches

if TYPE_CHECKING:
    from marted.primitives import Primitives

log = structlog.get_logger(__name__)

# Scans a sweep takes at its last gimbal offset, while the servos catch up (see sweep).
SWEEP_TAIL_SCANS = 4


def sweep_pitches_rad(config: Config) -> list[float]:
    """Gimbal pitch offsets of one sweep (positive: beam down), far ground first."""
    cfg = config.sass
    if cfg.sweep_spacing == "ground_range":
        pitches = ground_range_pitches(config.rover.lidar_height_m, cfg.sweep_near_m, cfg.sweep_far_m,
                                       cfg.sweep_scans)
        return [float(p) for p in pitches[::-1]]
    top, bottom = math.radians(cfg.sweep_max_pitch_deg), math.radians(cfg.sweep_min_pitch_deg)
    n = cfg.sweep_scans
    return [-(top + (bottom - top) * k / (n - 1)) for k in range(n)]


async def sweep(self: Primitives) -> Detection | None:
    """Stop, pitch the LIDAR through the sweep, detect obstacles, merge them into the map."""
    await self.stop_wheels()
    pitches = sweep_pitches_rad(self.config)
    self.set_gimbal_offsets(0.0, pitches[0])
    await self.wait(0.3)
    # One offset per scan period, each sent to the servos at once: left to the 100 ms gimbal
    # task only every fourth offset would reach them, and the far scan lines would lie four
    # times as far apart as planned. A few more scans at the last offset let the servos arrive
    # at the steep end.
    scans_task = asyncio.ensure_future(self.take_scans(len(pitches) + SWEEP_TAIL_SCANS))
    try:
        for pitch in pitches:
            self.set_gimbal_offsets(0.0, pitch)
            await self.steps.gimbal()
            await asyncio.sleep(0.025)
        scans = await scans_task
    finally:
        if not scans_task.done():
            scans_task.cancel()
        self.set_gimbal_offsets(0.0, 0.0)
    placed = self.core.assemble(scans)
    if placed is None:
        return None
    assembled, bodies = placed
    try:
        detection = await self.offload(self.core.detect, assembled)
    except PerceptionError as err:
        log.warning("sweep_failed", error=str(err))
        return None
    self.metrics.sweeps += 1
    grid = self.core.add_detection(detection)
    self.bus.publish(topics.SWEEP, topics.SweepEvent(self.clock.now_s(), scans, bodies, assembled, detection, grid))
    log.info("sweep", obstacles=len(detection.obstacles),
             rocks=len(detection.rocks), craters=len(detection.craters))
    return detection
