"""The hardware seams: one small interface per device, and the backend registry.

The daemon sees only these protocols; it cannot tell whether a Phidget, a Hokuyo, a CAN bus or
the simulator is behind them. Backends are named in ``[backends]`` of the config and imported
lazily, so a machine without a vendor library never imports it.

Errors live in :mod:`marted.errors`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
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


# A factory builds one device (not yet started) from the config and the clock.
Factory = Callable[["Config", "Clock"], Any]

# seam -> backend name -> "module:factory" for devices that stand alone.
BACKENDS: dict[str, dict[str, str]] = {
    "imu": {"phidget": "marted.drivers.phidget.imu:PhidgetImu"},
    "gimbal": {"phidget": "marted.drivers.phidget.servo:PhidgetGimbal"},
    "lidar": {"hokuyo": "marted.drivers.hokuyo.client:HokuyoLidar"},
    "drive": {"can": "marted.drivers.can.driver:CanDrive"},
}
# Backend families share one resource among their devices (the simulator: one simulated world):
# name -> "module:builder", ``builder(config, clock)`` giving the family's factory per seam.
FAMILIES: dict[str, str] = {"sim": "marted.sim.backends:factories_from_config"}


def _import(target: str) -> Any:
    module_name, _, attr = target.partition(":")
    return getattr(importlib.import_module(module_name), attr)


def _factories(config: Config, clock: Clock, seams: tuple[str, ...],
               families: Mapping[str, Mapping[str, Factory]] | None) -> dict[str, Factory]:
    named = {seam: getattr(config.backends, seam) for seam in seams}
    built: dict[str, Mapping[str, Factory]] = dict(families or {})
    out: dict[str, Factory] = {}
    for seam, name in named.items():
        if name in FAMILIES or name in built:
            if name not in built:
                built[name] = _import(FAMILIES[name])(config, clock)
            out[seam] = built[name][seam]
            continue
        try:
            target = BACKENDS[seam][name]
        except KeyError as err:
            known = sorted(set(BACKENDS[seam]) | set(FAMILIES))
            raise MartedError(f"no {seam} backend named {name!r}; known: {known}") from err
        out[seam] = _import(target)
    return out


def open_imu(config: Config, clock: Clock, families: Mapping[str, Mapping[str, Factory]] | None = None) -> Imu:
    """Build only the IMU named in ``config.backends`` (gyro zeroing needs nothing else)."""
    imu: Imu = _factories(config, clock, ("imu",), families)["imu"](config, clock)
    return imu


def open_devices(config: Config, clock: Clock,
                 families: Mapping[str, Mapping[str, Factory]] | None = None) -> Devices:
    """Build the four devices named in ``config.backends`` (not yet started).

    ``families`` supplies a family's factories ready-made (the simulation harness passes the
    simulator's, closed over its own world, to score the run against it).
    """
    f = _factories(config, clock, ("imu", "gimbal", "lidar", "drive"), families)
    return Devices(imu=f["imu"](config, clock), gimbal=f["gimbal"](config, clock),
                   lidar=f["lidar"](config, clock), drive=f["drive"](config, clock))
