"""The zeroing procedure (marted.zeroing.run_zeroing) on a scripted rover: each collection
is still, moving or broken as the script says, drawn from the simulated 1044 on a known plane."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

from marted.attitude import rotation as rot
from marted.attitude.zeroing import PRECHECK_S, RoverMoving, ZeroingError
from marted.config import AttitudeConfig, SimImuConfig
from marted.errors import DeviceDetached
from marted.messages import ImuSample
from marted.sim.imu_model import ImuModel
from marted.zeroing import run_zeroing

DEG = math.pi / 180.0
CFG = AttitudeConfig()
ROLL, PITCH = 3 * DEG, -5 * DEG
DT_S = 0.016


class ScriptedIo:
    """Collections follow ``script`` ("still", "turning", "bumped", "nan": 7 of 8 samples NaN,
    "some_nan": 2 of 3); time is virtual."""

    def __init__(self, script: list[str], seed: int = 0, detach_on_zero: bool = False) -> None:
        self.script = list(script)
        self.model = ImuModel(SimImuConfig(), np.random.default_rng(seed))
        self.t_s = 0.0
        self.collected: list[tuple[str, float]] = []
        self.zeroed = 0
        self.waits: list[float] = []
        self.detach_on_zero = detach_on_zero

    def now_s(self) -> float:
        return self.t_s

    async def wait(self, duration_s: float) -> None:
        self.waits.append(duration_s)
        self.t_s += duration_s

    async def zero_device(self) -> None:
        if self.detach_on_zero:
            raise DeviceDetached("imu", "detached while zeroing")
        self.zeroed += 1
        self.model.zero_gyro()
        self.t_s += 2.0

    async def collect(self, window_s: float) -> list[ImuSample]:
        kind = self.script.pop(0)
        self.collected.append((kind, window_s))
        R = np.array(rot.from_euler(ROLL, PITCH, 0.4)).reshape(3, 3)
        out = []
        for k in range(round(window_s / DT_S) + 1):
            t = self.t_s + k * DT_S
            w = np.array([0.0, 0.0, math.radians(4.0) * math.sin(3.0 * t)]) if kind == "turning" else np.zeros(3)
            a = np.array([0.4 * math.sin(20.0 * t), 0.0, 0.0]) if kind == "bumped" else np.zeros(3)
            s = self.model.sample(t, R, w, a)
            if (kind == "nan" and k % 8) or (kind == "some_nan" and k % 3):
                s = ImuSample(t_s=s.t_s, device_t_ms=s.device_t_ms, accel_g=(math.nan, 0.0, -1.0),
                              gyro_dps=s.gyro_dps)
            out.append(s)
        self.t_s += window_s
        return out


def test_still_rover_is_calibrated_once_against_the_true_plane() -> None:
    io = ScriptedIo(["still", "still"])
    cal = asyncio.run(run_zeroing(io, CFG, attempts=4, retry_s=2.0))
    assert math.degrees(cal.roll_rad) == pytest.approx(3.0, abs=0.02)
    assert math.degrees(cal.pitch_rad) == pytest.approx(-5.0, abs=0.02)
    assert cal.device_zeroed and io.zeroed == 1 and io.waits == []
    assert io.collected == [("still", PRECHECK_S), ("still", CFG.zeroing_window_s)]
    assert max(abs(b) for b in cal.gyro_bias_dps) < 0.3  # the residual after the device zeroing


def test_moving_then_still_waits_and_retries() -> None:
    # Pre-check fails (turning), then the window fails (bumped), then all is still.
    io = ScriptedIo(["turning", "still", "bumped", "still", "still"])
    cal = asyncio.run(run_zeroing(io, CFG, attempts=3, retry_s=1.5))
    assert math.degrees(cal.pitch_rad) == pytest.approx(-5.0, abs=0.02)
    assert io.waits == [1.5, 1.5]
    assert io.zeroed == 2  # never while the pre-check failed
    assert [k for k, _ in io.collected] == ["turning", "still", "bumped", "still", "still"]


def test_always_moving_raises_rover_moving_with_the_last_reason() -> None:
    io = ScriptedIo(["turning"] * 4)
    with pytest.raises(RoverMoving) as info:
        asyncio.run(run_zeroing(io, CFG, attempts=4, retry_s=2.0))
    assert info.value.attempts == 4 and io.zeroed == 0 and io.waits == [2.0] * 3
    assert info.value.reason.startswith("gyro varies by up to ")
    assert str(info.value).startswith("rover is not still, refusing to zero: gyro varies by up to ")
    assert str(info.value).endswith(" (tried 4 times)")


def test_a_single_attempt_reports_the_window_as_is() -> None:
    io = ScriptedIo(["still", "bumped"])
    with pytest.raises(RoverMoving, match=r"^rover is not still, refusing to zero: accelerometer varies by up to "
                                          r"[0-9.]+ g \(still below 0.01 g\)$"):
        asyncio.run(run_zeroing(io, CFG))


def test_nan_samples_are_a_zeroing_error_not_motion() -> None:
    io = ScriptedIo(["nan", "nan"])
    with pytest.raises(ZeroingError, match=r"^gyro zeroing failed 2 times: only 8 valid IMU samples in the window "
                                           r"\(55 rejected\); need at least 10$") as info:
        asyncio.run(run_zeroing(io, CFG, attempts=2))
    assert not isinstance(info.value, RoverMoving) and io.zeroed == 0


def test_nan_samples_that_leave_enough_valid_ones_still_calibrate() -> None:
    io = ScriptedIo(["still", "some_nan"])
    cal = asyncio.run(run_zeroing(io, CFG))
    assert cal.samples == 63 and math.degrees(cal.roll_rad) == pytest.approx(3.0, abs=0.05)


def test_device_errors_pass_through_without_retries() -> None:
    io = ScriptedIo(["still"] * 4, detach_on_zero=True)
    with pytest.raises(DeviceDetached, match="detached while zeroing"):
        asyncio.run(run_zeroing(io, CFG, attempts=4, retry_s=1.0))
    assert io.waits == []


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="need attempts >= 1"):
        asyncio.run(run_zeroing(ScriptedIo([]), CFG, attempts=0))
