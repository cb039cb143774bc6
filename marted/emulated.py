"""The simulator behind the real drivers: ``marted sim --through-emulators``.

The SCIP 2.0 emulator serves the simulated LIDAR on a loopback TCP port and the motor
controller emulator answers on a python-can virtual bus, both backed by the same
:class:`marted.sim.rig.SimRig`. The daemon then runs the real :class:`HokuyoLidar` and
:class:`CanDrive` drivers over those transports, so a mission exercises the wire protocols end
to end.

Fidelity: the controller node takes its wheel travel from the simulated body (slip included)
instead of its own wheel model; commands reach the body at the physics step after they arrive,
as with the direct simulated drive.
"""

from __future__ import annotations

import itertools
from typing import Any

import can

from marted.clock import Clock
from marted.config import Config
from marted.drivers.can.codec import DriveCodec
from marted.drivers.can.emulator import MotorControllerEmulator
from marted.drivers.hokuyo.emulator import ScipEmulator, SimScanSource
from marted.sim.rig import SimRig

_channels = itertools.count()


class _RigDrive:
    """What the controller node needs of a drive model, forwarded to the rig's own."""

    def __init__(self, rig: SimRig) -> None:
        self._rig = rig
        self.cfg = rig.drive.cfg
        self.deadman_s = rig.drive.deadman_s
        self.max_speed_m_s = rig.drive.max_speed_m_s

    def command(self, t_s: float, left_m_s: float, right_m_s: float) -> None:
        self._rig.command_drive(t_s, left_m_s, right_m_s)

    def deadman_tripped(self, t_s: float) -> bool:
        return bool(self._rig.drive.deadman_tripped(t_s))

    def target(self, t_s: float) -> Any:
        return self._rig.drive.target(t_s)


class _RigWheels:
    """The controller's wheel state read from the simulated body (the rig does the motion)."""

    def __init__(self, rig: SimRig, clock: Clock) -> None:
        self._rig = rig
        self._clock = clock
        self.left_m = self.right_m = self.left_m_s = self.right_m_s = 0.0

    def step(self, dt_s: float, left_target_m_s: float, right_target_m_s: float,
             decel_m_s2: float | None = None) -> None:
        odo = self._rig.odometry(self._clock.now_s())
        self.left_m, self.right_m = odo.left_m, odo.right_m
        self.left_m_s, self.right_m_s = odo.left_m_s, odo.right_m_s

    def currents_a(self) -> tuple[float, float]:
        return 0.8 + 6.0 * abs(self.left_m_s), 0.8 + 6.0 * abs(self.right_m_s)


class EmulatorStack:
    def __init__(self, config: Config, clock: Clock, rig: SimRig) -> None:
        self.config = config
        self.clock = clock
        self.rig = rig
        self.scip: ScipEmulator | None = None
        self.controller: MotorControllerEmulator | None = None
        self._bus: can.BusABC | None = None

    async def start(self) -> Config:
        """Start both emulators; returns the config that points the real drivers at them."""
        self.scip = ScipEmulator(SimScanSource(self.rig, self.clock), self.clock, host="127.0.0.1", port=0)
        host, port = await self.scip.start()
        channel = f"marted-sim-{next(_channels)}"
        self._bus = can.Bus(interface="virtual", channel=channel)
        codec = DriveCodec.from_file(self.config.can.dbc_path)
        self.controller = MotorControllerEmulator(
            self._bus, codec, self.clock, node_id=self.config.can.controller_node_id,
            drive=_RigDrive(self.rig), model=_RigWheels(self.rig, self.clock))  # type: ignore[arg-type]
        await self.controller.start()
        return self.config.with_updates(
            backends={"lidar": "hokuyo", "drive": "can"},
            lidar={"host": host, "port": port},
            can={"interface": "virtual", "channel": channel},
        )

    async def stop(self) -> None:
        if self.controller is not None:
            await self.controller.stop()
        if self.scip is not None:
            await self.scip.stop()
        if self._bus is not None:
            self._bus.shutdown()
