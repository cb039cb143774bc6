"""The hardware seams: one small interface per device, and the backend registry.

The daemon sees only these protocols; it cannot tell whether a Phidget, a Hokuyo, a CAN bus or
the simulator is behind them. Backends are named in ``[backends]`` of the config and imported
lazily, so a machine without a vendor library never imports it.

Errors live in :mod:`marted.errors`.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from marted.errors import MartedError
from marted.messages import DriveCommand, GimbalState, ImuSample, LidarScan, WheelOdometry

if TYPE_CHECKING:
    from marted.clock import Clock
    from marted.config import Config


@runtime_checkable
class Imu(Protocol):
    """Phidgets 1044 or equivalent: samples at a fixed data interval, never dropped."""

    data_interval_ms: int

    async def start(self) -> None: ...
    async def stop(self) -> None: ...
    async def read(self) -> ImuSample:
        """The next sample (in order). Raises DeviceDetached / DeviceTimeout."""
        ...
    async def zero_gyro(self) -> None:
        """The device's own gyro zeroing; the rover must be still."""
        ...


@runtime_checkable
class Gimbal(Protocol):
    """The two servos of the LIDAR mount (roll outer, pitch inner)."""

    async def start(self) -> None: ...
    async def stop(self) -> None: ...
    async def set_target(self, roll_rad: float, pitch_rad: float) -> None: ...
    def state(self) -> GimbalState:
        """Best estimate of the servo angles now (servos report no position: a slew model)."""
        ...
    async def park(self) -> None: ...


@runtime_checkable
class Lidar(Protocol):
    """A 2D scanning LIDAR streaming scans (UTM-30LX-EW: 1081 steps, 25 ms)."""

    async def start(self) -> None: ...
    async def stop(self) -> None: ...
    async def scan(self) -> LidarScan:
        """The next complete scan. Raises DeviceTimeout / DeviceDetached."""
        ...


@runtime_checkable
class Drive(Protocol):
    """Skid-steer wheel speeds in, wheel odometry out; wheels stop without fresh commands."""

    async def start(self) -> None: ...
    async def stop(self) -> None: ...
    async def send(self, command: DriveCommand) -> None: ...
    def odometry(self) -> WheelOdometry:
        """The latest odometry received (check ``t_s`` for freshness)."""
        ...


@dataclass
class Devices:
    imu: Imu
    gimbal: Gimbal
    lidar: Lidar
    drive: Drive
    # The simulated world when any backend is simulated (ground truth for tests and summaries).
    rig: Any = None


# name -> "module:factory"; a factory takes (config, clock, rig) and returns the device.
BACKENDS: dict[str, dict[str, str]] = {
    "imu": {"sim": "marted.sim.backends:SimImu", "phidget": "marted.drivers.phidget.imu:PhidgetImu"},
    "gimbal": {"sim": "marted.sim.backends:SimGimbal",
               "phidget": "marted.drivers.phidget.servo:PhidgetGimbal"},
    "lidar": {"sim": "marted.sim.backends:SimLidar", "hokuyo": "marted.drivers.hokuyo.client:HokuyoLidar"},
    "drive": {"sim": "marted.sim.backends:SimDrive", "can": "marted.drivers.can.driver:CanDrive"},
}


def _factory(seam: str, name: str) -> Any:
    try:
        target = BACKENDS[seam][name]
    except KeyError as err:
        raise MartedError(f"no {seam} backend named {name!r}; known: {sorted(BACKENDS[seam])}") from err
    module_name, _, attr = target.partition(":")
    return getattr(importlib.import_module(module_name), attr)


def _make(seam: str, name: str, config: Config, clock: Clock, rig: Any) -> Any:
    """A real driver takes (config, clock); only a simulator backend takes the rig."""
    factory = _factory(seam, name)
    return factory(config, clock, rig) if name == "sim" else factory(config, clock)


def open_imu(config: Config, clock: Clock, rig: Any = None) -> Imu:
    """Build only the IMU named in ``config.backends`` (gyro zeroing needs nothing else)."""
    if rig is None and config.backends.imu == "sim":
        from marted.sim.rig import SimRig

        rig = SimRig.from_config(config, clock)
    imu: Imu = _make("imu", config.backends.imu, config, clock, rig)
    return imu


def open_devices(config: Config, clock: Clock, rig: Any = None) -> Devices:
    """Build the four devices named in ``config.backends`` (not yet started)."""
    b = config.backends
    if rig is None and "sim" in (b.imu, b.gimbal, b.lidar, b.drive):
        from marted.sim.rig import SimRig

        rig = SimRig.from_config(config, clock)
    return Devices(
        imu=_make("imu", b.imu, config, clock, rig),
        gimbal=_make("gimbal", b.gimbal, config, clock, rig),
        lidar=_make("lidar", b.lidar, config, clock, rig),
        drive=_make("drive", b.drive, config, clock, rig),
        rig=rig,
    )
