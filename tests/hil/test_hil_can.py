"""The CAN drive against the real motor controller: ``pytest tests/hil --hil --hil-can IF:CHANNEL``.

``IF:CHANNEL`` is a python-can interface and channel: ``socketcan:can0`` on the rover (bring can0
up first), ``slcan:/dev/ttyACM0`` or ``slcan:socket://host:port`` with a USB-CAN adapter.
The wheels turn: put the rover on blocks (wheels off the ground) before running these.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
from collections.abc import AsyncIterator

import can
import pytest

from marted.clock import LoopClock
from marted.config import Config
from marted.drivers.can.bus import open_bus
from marted.drivers.can.codec import WHEEL_SPEED_ID, DriveCodec, WheelSpeedFrame
from marted.drivers.can.driver import CanDrive
from marted.hal import Drive
from marted.messages import DriveCommand

pytestmark = pytest.mark.hil

SPEED_M_S = 0.10  # slow: the wheels are off the ground


@pytest.fixture
def can_config(request: pytest.FixtureRequest) -> Config:
    spec = str(request.config.getoption("--hil-can"))
    interface, sep, channel = spec.partition(":")
    if not sep or interface not in ("socketcan", "slcan", "virtual", "udp_multicast") or not channel:
        pytest.fail(f"--hil-can needs INTERFACE:CHANNEL, e.g. socketcan:can0 (got {spec!r})")
    return Config().with_updates(can={"interface": interface, "channel": channel})


@pytest.fixture
async def drive(can_config: Config) -> AsyncIterator[CanDrive]:
    device = CanDrive(can_config, LoopClock(asyncio.get_running_loop()))
    await device.start()
    try:
        yield device
    finally:
        await device.stop()


async def _command(drive: CanDrive, left: float, right: float, duration_s: float) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + duration_s
    while loop.time() < end:
        await drive.send(DriveCommand(loop.time(), left, right))
        await asyncio.sleep(0.02)


async def test_hil_controller_is_heard(drive: CanDrive) -> None:
    assert isinstance(drive, Drive)
    await _command(drive, 0.0, 0.0, 1.0)
    odo = drive.odometry()
    assert "odometry_stale" not in odo.faults, "no odometry from the controller: wiring, bitrate, termination?"
    assert odo.faults == (), f"controller or bus faults at rest: {odo.faults}"
    stats = drive.stats()
    assert stats.frames_bad == 0 and stats.sends_failed == 0
    assert stats.frames_repeated == 0, "the controller repeats its rolling counter: a stuck sender"
    assert "bus_off" not in stats.error_frames and "error_passive" not in stats.error_frames, stats.error_frames


def test_hil_socketcan_restarts_itself_after_bus_off(can_config: Config) -> None:
    if can_config.can.interface != "socketcan":
        pytest.skip("restart-ms is a socketcan setting")
    out = subprocess.run(["ip", "-details", "-json", "link", "show", can_config.can.channel],
                         capture_output=True, text=True, timeout=10)
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)[0]["linkinfo"]["info_data"]
    assert info.get("restart_ms", 0) > 0, (
        f"{can_config.can.channel} has no automatic bus-off restart: bring it up with restart-ms 100 "
        "(systemd-networkd [CAN] RestartSec=100ms)")


async def test_hil_wheels_follow_the_command_and_odometry_counts(drive: CanDrive) -> None:
    await _command(drive, 0.0, 0.0, 0.5)
    start = drive.odometry()
    await _command(drive, SPEED_M_S, -SPEED_M_S, 2.0)
    odo = drive.odometry()
    assert odo.left_m_s == pytest.approx(SPEED_M_S, abs=0.03)
    assert odo.right_m_s == pytest.approx(-SPEED_M_S, abs=0.03)
    assert odo.left_m - start.left_m > 0.1
    assert odo.right_m - start.right_m < -0.1
    assert drive.stats().frames_lost == 0


async def test_hil_driver_deadman_stops_the_wheels(drive: CanDrive) -> None:
    await _command(drive, SPEED_M_S, SPEED_M_S, 1.5)
    await asyncio.sleep(1.0)  # no more commands from the "daemon"
    odo = drive.odometry()
    assert "command_stale" in odo.faults
    assert abs(odo.left_m_s) < 0.01 and abs(odo.right_m_s) < 0.01


async def test_hil_controller_deadman_stops_the_wheels(can_config: Config) -> None:
    # No driver at all: raw frames, then silence. The controller's own deadman must stop the wheels.
    codec = DriveCodec.from_file(can_config.can.dbc_path)
    bus = open_bus(can_config.can)
    try:
        for counter in range(1, 60):
            bus.send(can.Message(arbitration_id=0x100, is_extended_id=False,
                                 data=codec.encode_command(SPEED_M_S, SPEED_M_S, True, counter)))
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.8)
        while bus.recv(0.0) is not None:
            pass  # frames queued while we were sending: only what comes now counts
        speeds: list[WheelSpeedFrame] = []
        while len(speeds) < 5:
            msg = bus.recv(1.0)
            assert msg is not None, "the controller went silent"
            if msg.arbitration_id == WHEEL_SPEED_ID:
                frame = codec.decode(msg.arbitration_id, bytes(msg.data))
                assert isinstance(frame, WheelSpeedFrame)
                speeds.append(frame)
        assert all(abs(f.left_m_s) < 0.01 and abs(f.right_m_s) < 0.01 for f in speeds)
    finally:
        bus.shutdown()
