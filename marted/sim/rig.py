"""The simulated hardware: one world, one rover body and its devices, on the shared clock.

The four simulated backends (:mod:`marted.sim.backends`) share one :class:`SimRig`. Physics is
advanced lazily: whoever needs the state at time ``t`` calls :meth:`SimRig.advance_to`, which
runs every fixed physics step (``sim.drive.physics_step_ms``) that starts before ``t``. Step
``n`` covers ``[t0 + n dt, t0 + (n + 1) dt]`` and uses the drive command that had arrived by its
start, so the result depends only on the commands and their times, never on who asked when:
the simulation is deterministic for a given seed and command history.

While the IMU streams, the rig produces its samples as physics passes their times (every
``imu.data_interval_ms`` on the grid ``k * interval``) into a queue, so a slow reader gets every
sample in order. Faults from ``sim.faults`` are time windows on the same clock. The last
``POSE_HISTORY_S`` of physics states are kept, so the sensor pose of a scan's every step can be
asked for once the scan is over (:meth:`SimRig.sensor_poses_at`). In full: ``docs/simulator.md``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from marted.clock import Clock
from marted.config import Config, ConfigError
from marted.messages import ImuSample, WheelOdometry
from marted.sim.drive_model import DriveModel
from marted.sim.imu_model import ImuModel
from marted.sim.rover import CollisionEvent, RoverBody, RoverState, rotation_log
from marted.sim.servo_model import GimbalServos
from marted.sim.world import World

FloatArray = npt.NDArray[np.float64]

# Samples kept for a reader that is behind (about 17 minutes at 16 ms); older ones are dropped
# and counted.
IMU_QUEUE_MAX = 1 << 16
_EPS_S = 1e-9
# Physics states kept for poses in the past (a scan's steps, a fix scored at its scan's time).
POSE_HISTORY_S = 1.0


@dataclass(frozen=True, slots=True)
class FaultWindow:
    """A fault active from ``start_s`` for ``length_s`` (``start_s < 0``: never; ``length_s < 0``: for good)."""

    start_s: float
    length_s: float

    def active(self, t_s: float) -> bool:
        if self.start_s < 0.0 or t_s < self.start_s - _EPS_S:
            return False
        return self.length_s < 0.0 or t_s < self.start_s + self.length_s - _EPS_S

    @property
    def end_s(self) -> float:
        """When it clears (inf when never)."""
        return math.inf if self.length_s < 0.0 else self.start_s + self.length_s


def start_pose(config: Config, rng: np.random.Generator) -> tuple[float, float, float]:
    """The rover's start (x_m, y_m, yaw_rad) from ``sim.start``; keys left out are drawn from ``rng``."""
    st, arena, rover = config.sim.start, config.arena, config.rover
    # Always draw, so a given key does not shift the draws of the others.
    k = int(rng.integers(4))
    ux, uy = float(rng.random()), float(rng.random())
    yaw_rad = math.radians(st.yaw_deg) if st.yaw_deg is not None else k * math.pi / 2.0
    c, s = abs(math.cos(yaw_rad)), abs(math.sin(yaw_rad))
    hx = c * rover.length_m / 2.0 + s * rover.width_m / 2.0
    hy = s * rover.length_m / 2.0 + c * rover.width_m / 2.0
    # A drawn position leaves room to turn in place (the mission's first move): the judges
    # place the rover anywhere in the zone, but a rover that cannot turn there has to be
    # placed again, so the simulator does not generate such starts.
    turn_r = 0.5 * math.hypot(rover.length_m, rover.width_m)
    problems = []
    if st.x_m is None:
        lo, hi = turn_r + st.margin_m, arena.start_zone_end_m - turn_r - st.margin_m
        if hi < lo:
            problems.append(f"sim.start: the rover ({hx * 2:.2f} m long at this heading) does not fit the "
                            f"starting zone with margin_m {st.margin_m}")
        x_m = lo + ux * max(0.0, hi - lo)
    else:
        x_m = st.x_m
        if not hx <= x_m <= arena.length_m - hx:
            problems.append(f"sim.start.x_m: the footprint must lie inside the arena ({hx:.3f} to "
                            f"{arena.length_m - hx:.3f} m at this heading, got {x_m})")
    if st.y_m is None:
        lo, hi = turn_r + st.margin_m, arena.width_m - turn_r - st.margin_m
        y_m = lo + uy * max(0.0, hi - lo)
    else:
        y_m = st.y_m
        if not hy <= y_m <= arena.width_m - hy:
            problems.append(f"sim.start.y_m: the footprint must lie inside the arena ({hy:.3f} to "
                            f"{arena.width_m - hy:.3f} m at this heading, got {y_m})")
    if problems:
        raise ConfigError("<config>", problems)
    return x_m, y_m, yaw_rad


class SimRig:
    """World + rover body + IMU model + gimbal servos + motor controllers, advanced to the clock."""

    def __init__(self, config: Config, clock: Clock, world: World, x_m: float, y_m: float, yaw_rad: float,
                 streams: list[np.random.Generator]) -> None:
        self.config = config
        self.clock = clock
        self.world = world
        rover_rng, imu_rng, lidar_rng, device_rng = streams
        self.t0_s = clock.now_s()
        d = config.sim.drive
        self.step_s = d.physics_step_ms * 1e-3
        self.rover = RoverBody(config.rover, world, x_m, y_m, yaw_rad, d.slip, rover_rng, t_s=self.t0_s,
                               slip_jitter=d.slip_jitter, accel_filter_s=d.accel_filter_ms * 1e-3)
        self.imu_model = ImuModel(config.sim.imu, imu_rng, config.imu.data_interval_ms, device_epoch_s=self.t0_s)
        self.servos = GimbalServos(config.gimbal, self.t0_s)
        self.drive = DriveModel(d, config.rover)
        self.lidar_rng = lidar_rng
        # The UTM-30LX-EW's 24-bit millisecond counter started long before the run.
        self.lidar_clock_offset_ms = int(device_rng.integers(0, 1 << 24))
        self.collisions: list[CollisionEvent] = []
        f = config.sim.faults
        self.imu_fault = FaultWindow(f.imu_detach_at_s, f.imu_reattach_after_s)
        self.lidar_fault = FaultWindow(f.lidar_disconnect_at_s, f.lidar_reconnect_after_s)
        self.can_fault = FaultWindow(f.can_silence_at_s, f.can_silence_for_s)
        self.imu_nan = FaultWindow(f.imu_nan_at_s, f.imu_nan_for_s)
        self.imu_jump = FaultWindow(f.imu_time_jump_at_s, -1.0)
        self.imu_jump_ms = f.imu_time_jump_ms
        self.imu_motion = FaultWindow(f.imu_motion_at_s, f.imu_motion_for_s)
        self.lidar_stall = FaultWindow(f.lidar_stall_at_s, f.lidar_stall_for_s)
        self.lidar_garbage = FaultWindow(f.lidar_garbage_at_s, f.lidar_garbage_for_s)
        self.can_stuck = FaultWindow(f.can_stuck_at_s, f.can_stuck_for_s)
        self.can_bus_off = FaultWindow(f.can_bus_off_at_s, f.can_bus_off_for_s)
        self._n = 0
        self._prev_state = self.rover.state
        self._pre_silence_state = self.rover.state
        self._recent: deque[RoverState] = deque([self.rover.state],
                                                maxlen=max(4, math.ceil(POSE_HISTORY_S / self.step_s) + 2))
        # IMU streaming state.
        self.imu_interval_s = config.imu.data_interval_ms * 1e-3
        self._imu_on = False
        self._imu_k = 0
        self._imu_queue: deque[ImuSample] = deque()
        self._imu_R_last: FloatArray | None = None
        self._imu_t_last = 0.0
        self._imu_missed = False
        self.imu_overflow = 0

    @classmethod
    def from_config(cls, config: Config, clock: Clock, world: World | None = None) -> SimRig:
        """The rig for ``config`` (world generated from ``sim.seed`` unless given)."""
        streams = [np.random.default_rng(s) for s in np.random.SeedSequence(config.sim.seed).spawn(5)]
        x_m, y_m, yaw_rad = start_pose(config, streams[4])
        if world is None:
            world = World.generate(config, config.sim.seed)
        return cls(config, clock, world, x_m, y_m, yaw_rad, streams[:4])

    # -- time ----------------------------------------------------------------------------------

    @property
    def physics_t_s(self) -> float:
        return self.t0_s + self._n * self.step_s

    def advance_to(self, t_s: float) -> None:
        """Run every physics step that starts before ``t_s``."""
        if not math.isfinite(t_s):
            raise ValueError(f"advance_to needs a finite time (got {t_s})")
        n_end = math.ceil((t_s - self.t0_s) / self.step_s - 1e-6)
        while self._n < n_end:
            self._step()

    def _step(self) -> None:
        t_a = self.physics_t_s
        t_b = self.t0_s + (self._n + 1) * self.step_s
        target = self.drive.target(t_a)
        self._prev_state = self.rover.state
        events = self.rover.step(self.step_s, target.left_m_s, target.right_m_s, target.decel_m_s2, t_end_s=t_b)
        self._n += 1
        self._recent.append(self.rover.state)
        self.collisions.extend(events)
        if self.can_down(t_b - 2.0 * _EPS_S) is None:
            # The last odometry frame that gets out before a CAN fault (silence, stuck, bus-off).
            self._pre_silence_state = self.rover.state
        if self._imu_on:
            self._imu_samples_until(t_b)

    # -- IMU -----------------------------------------------------------------------------------

    def imu_start(self, t_s: float) -> None:
        """Start streaming: the first sample is the first grid time at or after ``t_s``."""
        self.advance_to(t_s)
        self._imu_on = True
        self._imu_k = max(self._imu_k, math.ceil(t_s / self.imu_interval_s - 1e-6))
        # Samples already covered by physics come from the current state (at most one step old).
        self._imu_R_last = None
        self._imu_samples_until(self.physics_t_s)

    def imu_stop(self) -> None:
        self._imu_on = False
        self._imu_queue.clear()

    FAULT_KINDS = ("imu_detach", "imu_nan", "imu_time_jump", "imu_motion", "lidar_disconnect", "lidar_stall",
                   "lidar_garbage", "can_silence", "can_stuck", "can_bus_off")

    def inject(self, kind: str, start_s: float, length_s: float) -> None:
        """Start fault ``kind`` (one of :attr:`FAULT_KINDS`) at ``start_s`` for ``length_s``
        (negative: for good), replacing what the config set for it."""
        window = FaultWindow(start_s, length_s)
        attr = {"imu_detach": "imu_fault", "imu_time_jump": "imu_jump", "lidar_disconnect": "lidar_fault",
                "can_silence": "can_fault"}.get(kind, kind)
        if kind not in self.FAULT_KINDS:
            raise ValueError(f"unknown fault kind {kind!r} (one of {', '.join(self.FAULT_KINDS)})")
        setattr(self, attr, window)

    def can_down(self, t_s: float) -> str | None:
        """Which CAN fault holds at ``t_s`` (commands lost, odometry frozen), or None."""
        if self.can_fault.active(t_s):
            return "silence"
        if self.can_stuck.active(t_s):
            return "controller stuck: frame counters not advancing"
        if self.can_bus_off.active(t_s):
            return "bus-off"
        return None

    def imu_pop(self) -> ImuSample | None:
        return self._imu_queue.popleft() if self._imu_queue else None

    def imu_next_t_s(self) -> float:
        """When the next sample is due (its physics step must have run)."""
        return self._imu_k * self.imu_interval_s

    def _imu_samples_until(self, t_b: float) -> None:
        rover = self.rover
        while self._imu_k * self.imu_interval_s <= t_b + _EPS_S:
            t_k = self._imu_k * self.imu_interval_s
            self._imu_k += 1
            if self.imu_fault.active(t_k):
                self._imu_missed = True
                continue
            if self._imu_missed:
                # Re-attached: the device restarts (timestamps from zero, a new power-on bias).
                self._imu_missed = False
                self.imu_model.power_cycle(min(t_k, self.imu_fault.end_s))
                self._imu_R_last = None
            R = rover.R()
            if self._imu_R_last is not None and t_k > self._imu_t_last:
                # The mean rate over the interval: integrating it reproduces the attitude.
                omega = rotation_log(self._imu_R_last.T @ R) / (t_k - self._imu_t_last)
            else:
                omega = rover.body_rates_rad_s()
            self._imu_R_last, self._imu_t_last = R, t_k
            sample = self.imu_model.sample(t_k, R, omega, rover.lin_accel_arena_m_s2())
            sample = self._disturbed(sample, t_k)
            if len(self._imu_queue) >= IMU_QUEUE_MAX:
                self._imu_queue.popleft()
                self.imu_overflow += 1
            self._imu_queue.append(sample)

    def _disturbed(self, sample: ImuSample, t_k: float) -> ImuSample:
        """The sample as the faults of ``sim.faults`` change it (NaN, clock jump, shaking)."""
        if self.imu_nan.active(t_k):
            nan = (math.nan, math.nan, math.nan)
            return ImuSample(sample.t_s, sample.device_t_ms, nan, nan)
        device_t_ms = sample.device_t_ms + (self.imu_jump_ms if self.imu_jump.active(t_k) else 0.0)
        accel, gyro = sample.accel_g, sample.gyro_dps
        if self.imu_motion.active(t_k):
            # Rocking at 2 Hz, 4 deg/s and 0.03 g: far above the stillness thresholds.
            w = 2.0 * math.pi * 2.0 * t_k
            gyro = (gyro[0] + 4.0 * math.sin(w), gyro[1] + 4.0 * math.cos(w), gyro[2])
            accel = (accel[0] + 0.03 * math.sin(w), accel[1], accel[2] + 0.03 * math.cos(w))
        return ImuSample(sample.t_s, device_t_ms, accel, gyro)

    # -- drive ---------------------------------------------------------------------------------

    def command_drive(self, t_s: float, left_m_s: float, right_m_s: float) -> None:
        """A command reaching the motor controllers at ``t_s`` (applies from the next step)."""
        self.advance_to(t_s)
        self.drive.command(t_s, left_m_s, right_m_s)

    def odometry(self, t_s: float) -> WheelOdometry:
        """The controllers' odometry as of the last physics step at or before ``t_s``."""
        self.advance_to(t_s)
        s = self.rover.state if self.physics_t_s <= t_s + _EPS_S else self._prev_state
        return self.drive.odometry(s.t_s, s.left_m, s.right_m, s.left_m_s, s.right_m_s)

    def odometry_before_silence(self) -> WheelOdometry:
        """The last odometry the controllers sent before the current CAN fault."""
        self.advance_to(self.can_fault.start_s)
        s = self._pre_silence_state
        return self.drive.odometry(s.t_s, s.left_m, s.right_m, s.left_m_s, s.right_m_s)

    # -- truth and poses -----------------------------------------------------------------------

    def truth(self) -> RoverState:
        """Ground truth now (physics advanced to the clock)."""
        self.advance_to(self.clock.now_s())
        return self.rover.state

    def pose_at(self, t_s: float) -> tuple[float, float, float, float, float, float]:
        """(x, y, z, roll, pitch, yaw) at ``t_s``, interpolated between the physics states about it
        (within the last ``POSE_HISTORY_S``; earlier times get the oldest state kept)."""
        self.advance_to(t_s)
        a, b = self._prev_state, self.rover.state
        if t_s < a.t_s - _EPS_S:
            row = self.poses_at(np.array([t_s]))[0]
            return (float(row[0]), float(row[1]), float(row[2]), float(row[3]), float(row[4]), float(row[5]))
        span = b.t_s - a.t_s
        f = 1.0 if span <= 0.0 else min(1.0, max(0.0, (t_s - a.t_s) / span))
        dyaw = (b.yaw_rad - a.yaw_rad + math.pi) % (2.0 * math.pi) - math.pi
        return (a.x_m + f * (b.x_m - a.x_m), a.y_m + f * (b.y_m - a.y_m), a.z_m + f * (b.z_m - a.z_m),
                a.roll_rad + f * (b.roll_rad - a.roll_rad), a.pitch_rad + f * (b.pitch_rad - a.pitch_rad),
                a.yaw_rad + f * dyaw)

    def sensor_pose_at(self, t_s: float) -> tuple[FloatArray, FloatArray]:
        """LIDAR (R_sensor_to_arena, p_sensor_arena) at ``t_s``: rover pose, mount, gimbal angles."""
        from marted.sim.lidar_model import sensor_pose

        x, y, z, roll, pitch, yaw = self.pose_at(t_s)
        g_roll, g_pitch = self.servos.angles_at(t_s)
        return sensor_pose(x, y, z, roll, pitch, yaw, g_roll, g_pitch, self.config.rover)

    def poses_at(self, times_s: FloatArray) -> FloatArray:
        """Rows (x, y, z, roll, pitch, yaw) at each of ``times_s`` (N), linear between the physics
        states about each time, as :meth:`pose_at` is."""
        t = np.asarray(times_s, dtype=np.float64).reshape(-1)
        if not np.isfinite(t).all():
            raise ValueError("poses_at needs finite times")
        if t.size:
            self.advance_to(float(t.max()))
        lo = float(t.min()) if t.size else self.physics_t_s
        states: list[RoverState] = []
        for s in reversed(self._recent):
            states.append(s)
            if s.t_s <= lo:
                break
        states.reverse()
        ts = np.array([s.t_s for s in states])
        cols = [np.array([getattr(s, k) for s in states]) for k in ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad")]
        yaw = np.unwrap(np.array([s.yaw_rad for s in states]))
        out = np.stack([np.interp(t, ts, c) for c in (*cols, yaw)], axis=1)
        out[:, 5] = (out[:, 5] + math.pi) % (2.0 * math.pi) - math.pi
        return out

    def sensor_poses_at(self, times_s: FloatArray, gimbal_roll_rad: FloatArray,
                        gimbal_pitch_rad: FloatArray) -> tuple[FloatArray, FloatArray]:
        """LIDAR poses at each of ``times_s`` (N x 3 x 3, N x 3) with the given gimbal angles (N or
        one), for a scan whose steps are measured one after another."""
        from marted.sim.lidar_model import sensor_poses

        q = self.poses_at(times_s)
        return sensor_poses(q[:, 0], q[:, 1], q[:, 2], q[:, 3], q[:, 4], q[:, 5], gimbal_roll_rad,
                            gimbal_pitch_rad, self.config.rover)

    def scan_sensor_poses(self, t_stamp_s: float, first_step: int, last_step: int,
                          gimbal_at_stamp: tuple[float, float],
                          scan_period_s: float = 0.025) -> tuple[FloatArray, FloatArray]:
        """Per-step LIDAR poses of a scan stamped ``t_stamp_s`` (step 0's time), asked for once its
        last step is measured. ``gimbal_at_stamp`` are the servo angles read at the stamp: the
        servos' closed form holds only from their latest command on, so between the stamp and
        the last step the angles are taken as linear."""
        from marted.sim.lidar_model import step_times_s

        times = step_times_s(t_stamp_s, first_step, last_step, scan_period_s)
        g0 = np.asarray(gimbal_at_stamp, dtype=np.float64)
        g1 = np.asarray(self.servos.angles_at(float(times[-1])), dtype=np.float64)
        f = (times - t_stamp_s) / max(float(times[-1]) - t_stamp_s, 1e-12)
        return self.sensor_poses_at(times, g0[0] + f * (g1[0] - g0[0]), g0[1] + f * (g1[1] - g0[1]))

    def sensor_pose_now(self) -> tuple[FloatArray, FloatArray]:
        return self.sensor_pose_at(self.clock.now_s())
