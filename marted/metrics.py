"""The daemon's own counters, for the summary, the bench and the tests (no ground truth here:
the simulator scores fixes and tracking against its truth from the bus, in :mod:`marted.simrun`)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field


@dataclass
class Metrics:
    fixes: int = 0
    fixes_rejected: int = 0
    moving_fixes: int = 0  # of the fixes, those from scans taken on the move
    residual_tilt_rad: deque[float] = field(default_factory=lambda: deque(maxlen=200_000))
    imu_samples: int = 0
    imu_rejected: int = 0
    # How long after its device time each IMU sample was integrated (ms): the 16 ms loop's lateness.
    attitude_lateness_ms: deque[float] = field(default_factory=lambda: deque(maxlen=100_000))
    sweeps: int = 0
    plans: int = 0
    replans: int = 0
    driven_m: float = 0.0  # the tracked pose's displacement over every leg, summed
    planned_paths: list[list[tuple[float, float]]] = field(default_factory=list)
    faults_seen: list[tuple[float, str, str]] = field(default_factory=list)
