"""Where the SCIP emulator's scans come from: the simulated arena, or an analytic room.

A source measures on the injected clock's 25 ms grid (2400 rpm, PP ``SCAN:2400``) and returns
1081 distances in mm with SCIP error values (1..5, below DMIN) where there is no distance, or
every echo of every step with its intensity (:class:`EchoScan`, UTM-30LX-EW multi-echo).
:class:`SimScanSource` ray-casts the simulator's LIDAR at the rig's pose at each scan's own time,
with the simulator's echoes, intensities and airborne dust (:mod:`marted.sim.dust`) when the
mission has dust or streams intensities or echoes, as the plain simulator's LIDAR does;
:class:`SyntheticScanSource` is an empty rectangular room for tests and benches.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from marted.clock import Clock, sleep_until
from marted.messages import RangeCode

from .codec import (
    DMIN_MM,
    FRONT_STEP,
    STEP_COUNT,
    STEP_RAD,
)
from .payload import MAX_INTENSITY, EchoScan
from .scans import MAX_ECHOES

SCAN_PERIOD_S = 0.025  # 2400 rpm
MAX_DISTANCE_MM = 60_000  # PP DMAX

_SCIP_CODES = {RangeCode.NO_OBJECT: 1, RangeCode.TOO_NEAR: 2, RangeCode.MEASUREMENT_ERROR: 3,
               RangeCode.OUT_OF_RANGE_NEAR: 4, RangeCode.OTHER: 5}


@runtime_checkable
class ScanSource(Protocol):
    """Where the emulator's scans come from.

    ``next_scan`` waits (on the injected clock) until the next scan is measured and returns its
    time in ms on that clock (the emulator maps it into the 24-bit counter) and 1081 distances
    in mm, with SCIP error values (1..5, below DMIN) where there is no distance; or an
    :class:`EchoScan` of 1081 steps when the source measures every echo and its intensity.
    """

    async def next_scan(self) -> tuple[int, list[int] | npt.NDArray[np.integer] | EchoScan]: ...


def source_link_down(source: ScanSource, t_s: float) -> bool:
    """A source may also have ``link_down(t_s) -> bool`` (the simulator's disconnect window):
    while it is true the emulator drops its client and refuses connections."""
    check = getattr(source, "link_down", None)
    return bool(check(t_s)) if callable(check) else False


def _next_boundary_s(clock: Clock, period_s: float, last_s: float) -> float:
    """The next scan time on the ``k * period`` grid after now, and always a whole period after
    the last one: a clock a few ulps short of a boundary (time standing on a timer asyncio ran
    early) must never measure the same scan twice."""
    k = math.floor(clock.now_s() / period_s + 1e-6) + 1
    return max(k * period_s, last_s + period_s)


def ranges_to_distances(ranges_m: npt.ArrayLike, codes: npt.ArrayLike) -> npt.NDArray[np.uint32]:
    """SCIP distances in mm from metres (NaN invalid) and :class:`RangeCode` values.

    A valid range is rounded to whole mm (the sensor's resolution) and kept at or above DMIN so
    it can never be mistaken for an error code; an invalid one becomes its SCIP error value.
    """
    r = np.asarray(ranges_m, dtype=np.float64)
    c = np.asarray(codes).astype(np.int64)
    valid = (c == RangeCode.VALID) & np.isfinite(r)
    mm = np.clip(np.rint(np.where(valid, r, 0.0) * 1000.0), DMIN_MM, MAX_DISTANCE_MM)
    errors = np.where((c >= 1) & (c <= 5), c, _SCIP_CODES[RangeCode.OTHER])
    return np.where(valid, mm, errors).astype(np.uint32)


def echoes_to_wire(ranges_m: npt.ArrayLike, codes: npt.ArrayLike, echo_ranges_m: npt.ArrayLike,
                   echo_intensities: npt.ArrayLike) -> EchoScan:
    """The wire form of a multi-echo scan: mm and 3-char intensities, (steps, 3) each.

    ``ranges_m``/``codes`` are the first echo (an error code where there is none);
    ``echo_ranges_m``/``echo_intensities`` are every echo, nearest first, NaN where a step has
    fewer. Column 0 is the first echo with its SCIP error value where invalid (intensity 0);
    columns 1 and 2 hold whole mm of the extra echoes (at least DMIN), 0 where there is none.
    """
    er = np.asarray(echo_ranges_m, dtype=np.float64)
    ei = np.asarray(echo_intensities, dtype=np.float64)
    if er.ndim != 2 or er.shape[1] != MAX_ECHOES or ei.shape != er.shape:
        raise ValueError(f"echoes need shape (steps, {MAX_ECHOES}) (got {er.shape} and {ei.shape})")
    first = ranges_to_distances(ranges_m, codes)
    present = np.isfinite(er)
    mm = np.where(present, np.clip(np.rint(np.where(present, er, 0.0) * 1000.0), DMIN_MM, MAX_DISTANCE_MM), 0)
    mm[:, 0] = first
    strength = np.clip(np.rint(np.where(present, ei, 0.0)), 1, MAX_INTENSITY)
    strength = np.where(present, strength, 0)
    strength[:, 0] = np.where(first >= DMIN_MM, strength[:, 0], 0)
    return EchoScan(mm.astype(np.uint32), strength.astype(np.uint32))


class SyntheticScanSource:
    """Analytic scans of an empty rectangular room from a slowly turning sensor (deterministic).

    For tests and bench work without the simulator: the sensor stands at ``(x_m, y_m)`` inside a
    ``length_m`` x ``width_m`` rectangle and turns at ``turn_rate_rad_s``, so successive scans
    differ. Every 101st step carries an error code (cycling 1..5) so error values are exercised.
    """

    def __init__(self, clock: Clock, *, length_m: float = 7.38, width_m: float = 3.78,
                 x_m: float = 1.0, y_m: float = 1.5, turn_rate_rad_s: float = 0.2,
                 period_s: float = SCAN_PERIOD_S) -> None:
        self._clock = clock
        self.length_m, self.width_m = length_m, width_m
        self.x_m, self.y_m = x_m, y_m
        self.turn_rate_rad_s = turn_rate_rad_s
        self.period_s = period_s
        self._last_s = -math.inf

    def distances_at(self, t_s: float) -> npt.NDArray[np.uint32]:
        yaw = self.turn_rate_rad_s * t_s
        a = yaw + (np.arange(STEP_COUNT) - FRONT_STEP) * STEP_RAD
        dx, dy = np.cos(a), np.sin(a)
        with np.errstate(divide="ignore", invalid="ignore"):
            tx = np.where(dx > 0, (self.length_m - self.x_m) / dx, np.where(dx < 0, -self.x_m / dx, np.inf))
            ty = np.where(dy > 0, (self.width_m - self.y_m) / dy, np.where(dy < 0, -self.y_m / dy, np.inf))
        r = np.minimum(tx, ty)
        codes = np.zeros(STEP_COUNT, dtype=np.uint8)
        marked = np.arange(0, STEP_COUNT, 101)
        codes[marked] = (marked // 101) % 5 + 1
        return ranges_to_distances(r, codes)

    async def next_scan(self) -> tuple[int, npt.NDArray[np.uint32]]:
        t_s = self._last_s = _next_boundary_s(self._clock, self.period_s, self._last_s)
        await sleep_until(self._clock, t_s)
        return round(t_s * 1000.0), self.distances_at(t_s)


@dataclass(frozen=True, slots=True)
class SimScanRecord:
    """One scan as simulated and as sent: metres and codes from the model, mm on the wire.

    With echoes: ``echoes`` as sent and ``echo_is_dust`` (steps, 3), the simulator's truth of
    which echoes the dust returned.
    """

    t_ms: int
    ranges_m: npt.NDArray[np.float64]
    codes: npt.NDArray[np.uint8]
    distances_mm: npt.NDArray[np.uint32]
    echoes: EchoScan | None = None
    echo_is_dust: npt.NDArray[np.bool_] | None = None

    @property
    def dust_echoes(self) -> int:
        return 0 if self.echo_is_dust is None else int(np.count_nonzero(self.echo_is_dust))


class SimScanSource:
    """Scans of the simulated arena: the rig's LIDAR pose at each 25 ms boundary, ray-cast.

    ``rig`` is a :class:`marted.sim.rig.SimRig`; its clock, ``sim.lidar`` settings and LIDAR
    noise stream are used unless given, so a run is repeatable for a seed. Ranges come from
    :func:`marted.sim.lidar_model.simulate_scan` over all 1081 steps; with ``echoes`` (default:
    the rig has dust on, or its ``lidar.stream_command`` is not MD) from
    :func:`~marted.sim.lidar_model.simulate_echo_scan` with the rig's dust field, which draws the
    same surface ranges and adds the echoes and intensities every reply then carries.
    ``history`` > 0 keeps that many of the latest scans as :class:`SimScanRecord`.
    """

    def __init__(self, rig: Any, clock: Clock | None = None, lidar_cfg: Any = None, *,
                 rng: np.random.Generator | None = None, period_s: float = SCAN_PERIOD_S,
                 history: int = 0, echoes: bool | None = None) -> None:
        self._rig = rig
        self._clock: Clock = clock if clock is not None else rig.clock
        self._lidar_cfg = lidar_cfg if lidar_cfg is not None else rig.config.sim.lidar
        self._rng: np.random.Generator = rng if rng is not None else rig.lidar_rng
        self.period_s = period_s
        self.history: list[SimScanRecord] = []
        self._history_max = history
        self._last_s = -math.inf
        if echoes is None:
            cfg = getattr(rig, "config", None)
            dust_on = bool(cfg is not None and cfg.sim.dust.enabled)
            echoes = dust_on or (cfg is not None and cfg.lidar.stream_command != "MD")
        self.echoes = echoes
        self.dust_echoes = 0  # dust echoes in the scans measured (the simulator's truth)

    def link_down(self, t_s: float) -> bool:
        """Inside the ``sim.faults.lidar_disconnect_at_s`` window of the rig."""
        fault = getattr(self._rig, "lidar_fault", None)
        return bool(fault.active(t_s)) if fault is not None else False

    def _moving_sensor_poses(self, t_s: float) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """Per-step LIDAR poses of the scan stamped ``t_s`` (step 0's time, SCIP 2.0), the body's
        motion carried on from its twist over the scan period before the stamp: the scan is
        sent at its stamp, before physics has passed its last step. Over 25 ms at the rover's
        0.8 m/s^2 that is within 0.25 mm of the true path; the servo angles are the stamp's."""
        from marted.sim.lidar_model import sensor_poses, step_times_s

        rig = self._rig
        q = rig.poses_at(np.array([t_s - self.period_s, t_s]))
        rate = (q[1] - q[0]) / self.period_s
        rate[5] = math.remainder(float(q[1, 5] - q[0, 5]), 2.0 * math.pi) / self.period_s
        dt = step_times_s(t_s, 0, STEP_COUNT - 1, self.period_s) - t_s
        steps = q[1][None, :] + rate[None, :] * dt[:, None]
        g_roll, g_pitch = rig.servos.angles_at(t_s)
        x, y, z, roll, pitch, yaw = steps.T
        return sensor_poses(x, y, z, roll, pitch, yaw, g_roll, g_pitch, rig.config.rover)

    def scan_at(self, t_s: float, gimbal_at_stamp: tuple[float, float] | None = None) -> SimScanRecord:
        """The scan stamped ``t_s``; with ``gimbal_at_stamp`` (the servo angles read at the stamp)
        each step is cast from the sensor pose at its own time, asked of physics once the last
        step is past; else with ``sim.lidar.scan_motion`` each step from the pose the body's
        twist carries it to (:meth:`_moving_sensor_poses`), and without it all from the stamp's."""
        from marted.sim.lidar_model import simulate_echo_scan, simulate_scan

        rig = self._rig
        motion = bool(getattr(self._lidar_cfg, "scan_motion", False)) and hasattr(rig, "poses_at")
        if gimbal_at_stamp is not None:
            R, p = rig.scan_sensor_poses(t_s, 0, STEP_COUNT - 1, gimbal_at_stamp, self.period_s)
        elif motion:
            R, p = self._moving_sensor_poses(t_s)
        elif hasattr(rig, "sensor_pose_at"):
            R, p = rig.sensor_pose_at(t_s)  # the pose at the scan's own time, not "now"
        else:
            rig.advance_to(t_s)
            R, p = rig.sensor_pose_now()
        t_ms = round(t_s * 1000.0)
        if not self.echoes:
            ranges_m, codes = simulate_scan(rig.world, R, p, self._rng, self._lidar_cfg, 0, STEP_COUNT - 1)
            return SimScanRecord(t_ms, np.asarray(ranges_m, dtype=np.float64),
                                 np.asarray(codes, dtype=np.uint8), ranges_to_distances(ranges_m, codes))
        from marted.sim.dust import field_of

        dust = field_of(rig)
        field = dust if dust is not None else field_of(rig, always=True)
        assert field is not None
        e = simulate_echo_scan(rig.world, R, p, self._rng, self._lidar_cfg, 0, STEP_COUNT - 1,
                               dust=dust, t_s=t_s, aux_rng=field.intensity_rng)
        wire = echoes_to_wire(e.ranges_m, e.codes, e.echo_ranges_m, e.echo_intensities)
        is_dust = np.asarray(e.echo_is_dust, dtype=bool)
        self.dust_echoes += int(np.count_nonzero(is_dust))
        return SimScanRecord(t_ms, np.asarray(e.ranges_m, dtype=np.float64), np.asarray(e.codes, dtype=np.uint8),
                             wire.distances_mm[:, 0].copy(), wire, is_dust)

    def warm_up(self) -> None:
        """Cast one scan with a throwaway noise stream (imports, caches), so the first real one
        costs what every other does; the seeded LIDAR noise is left untouched."""
        from marted.sim.lidar_model import simulate_echo_scan, simulate_scan

        poses = [self._rig.sensor_pose_now()]
        if bool(getattr(self._lidar_cfg, "scan_motion", False)) and hasattr(self._rig, "poses_at"):
            poses.append(self._moving_sensor_poses(self._clock.now_s()))  # the per-step signature
        for R, p in poses:
            simulate_scan(self._rig.world, R, p, np.random.default_rng(0), self._lidar_cfg, 0, STEP_COUNT - 1)
            if self.echoes:
                simulate_echo_scan(self._rig.world, R, p, np.random.default_rng(0), self._lidar_cfg, 0,
                                   STEP_COUNT - 1)

    async def next_scan(self) -> tuple[int, npt.NDArray[np.uint32] | EchoScan]:
        t_s = self._last_s = _next_boundary_s(self._clock, self.period_s, self._last_s)
        await sleep_until(self._clock, t_s)
        record = self.scan_at(t_s)
        if self._history_max:
            self.history.append(record)
            del self.history[:-self._history_max]
        return record.t_ms, record.echoes if record.echoes is not None else record.distances_mm

