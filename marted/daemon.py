"""The daemon: one asyncio process, one task table, the rover's parts wired together.

It composes the :class:`~marted.estimator.Estimator` (the synchronous core, shared with
``marted replay``), the :class:`~marted.steps.DeviceSteps` that move data between the devices
and the core, the :class:`~marted.primitives.Primitives` the mission drives the rover through,
the :class:`~marted.faults.FaultBoard` and the :class:`~marted.bus.Bus` its listeners subscribe
to. It cannot tell which backends are behind the devices.

Safety: the drive task sends zero whenever a fault is active, the operator paused or e-stopped,
or no leg is being followed; the wheels' own deadman stops them if the daemon stops sending.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import structlog

from marted import topics
from marted.bus import Bus
from marted.clock import Clock
from marted.config import Config
from marted.errors import DeviceError
from marted.estimator import Estimator
from marted.faults import FaultBoard, MissionFault
from marted.hal import Devices
from marted.messages import DriveCommand
from marted.metrics import Metrics
from marted.primitives import Primitives
from marted.sdnotify import Notifier
from marted.steps import DeviceSteps
from marted.tasks import TaskRunner, TaskSpec

__all__ = ["Daemon", "MissionFault"]

log = structlog.get_logger(__name__)


class Daemon:
    def __init__(self, config: Config, devices: Devices, clock: Clock, *, notifier: Notifier | None = None,
                 bus: Bus | None = None) -> None:
        self.config = config
        self.devices = devices
        self.clock = clock
        self.notifier = notifier or Notifier({})
        self.bus = bus or Bus()
        self.metrics = Metrics()
        self.board = FaultBoard(clock.now_s, self._record_state)
        self.metrics.faults_seen = self.board.seen
        self.core = Estimator(config)
        self.steps = DeviceSteps(config, devices, clock, self.core, self.bus, self.board, self.metrics,
                                 self.notifier)
        self.primitives = Primitives(config, clock, self.core, self.steps, self.board, self.bus, self.metrics,
                                     self._set_state)
        self.runner = TaskRunner(clock, self.task_table(),
                                 on_failure=lambda name, error: self.steps.fault(f"task_{name}", f"task died: {error}"))
        self.steps.healthy = self.runner.healthy
        self._stop_sends: set[asyncio.Task[None]] = set()

    # ------------------------------------------------------------------ the task table
    def task_table(self) -> list[TaskSpec]:
        t, s = self.config.tasks, self.steps
        return [
            TaskSpec("attitude", 0.0, t.attitude_budget_ms, s.attitude),
            TaskSpec("gimbal", t.gimbal_period_ms, t.gimbal_budget_ms, s.gimbal),
            TaskSpec("lidar", 0.0, t.lidar_budget_ms, s.lidar),
            TaskSpec("drive", t.drive_period_ms, t.drive_budget_ms, s.drive),
            TaskSpec("watchdog", t.watchdog_period_ms, t.watchdog_budget_ms, s.watchdog),
            TaskSpec("telemetry", t.telemetry_period_ms, t.telemetry_budget_ms, s.telemetry),
        ]

    def warm_up(self) -> None:
        """Load or compile every numba kernel before READY (first calls would take seconds)."""
        self.core.warm_up()

    async def start(self) -> None:
        d = self.devices
        for name, dev in (("imu", d.imu), ("gimbal", d.gimbal), ("lidar", d.lidar), ("drive", d.drive)):
            await dev.start()
            log.info("device_started", device=name, backend=type(dev).__name__)
        self.runner.start()

    async def stop(self) -> None:
        """Stop the wheels, park the gimbal, stop every task and device (SIGTERM path)."""
        self.steps.leg = None
        try:
            await self.devices.drive.send(DriveCommand(self.clock.now_s(), 0.0, 0.0))
        except DeviceError as err:
            log.warning("stop_drive_failed", error=str(err))
        await self.runner.stop()
        try:
            await self.devices.gimbal.park()
        except DeviceError as err:
            log.warning("park_failed", error=str(err))
        for dev in (self.devices.lidar, self.devices.imu, self.devices.gimbal, self.devices.drive):
            try:
                await dev.stop()
            except DeviceError as err:
                log.warning("device_stop_failed", device=type(dev).__name__, error=str(err))
        await self.primitives.shutdown()

    # ------------------------------------------------------------------ operator commands
    def estop(self) -> None:
        """Emergency stop: works in every state; the drive goes to zero at once and the mission's
        current step (a leg, a turn, a wait) ends now, not when it would have."""
        self.board.estopped = True
        log.warning("estop")
        self.steps.end_leg()
        self.steps.last_command = command = DriveCommand(self.clock.now_s(), 0.0, 0.0)
        task = asyncio.get_running_loop().create_task(self._send_stop(command))
        self._stop_sends.add(task)
        task.add_done_callback(self._stop_sends.discard)

    def pause(self) -> None:
        """Operator pause: the wheels stop and the current step ends (the mission waits in
        ``safe_stop`` until :meth:`resume`, then plans afresh from where the rover is)."""
        self.board.paused = True
        self.steps.end_leg()

    def resume(self) -> None:
        self.board.paused = False

    def request_abort(self) -> None:
        """Operator abort: the current step ends and the mission ends with the reason."""
        self.board.abort_requested = True
        self.pause()

    def halt(self) -> None:
        """End the current leg: the drive task sends zero from its next period on."""
        self.steps.end_leg()

    async def _send_stop(self, command: DriveCommand) -> None:
        try:
            await self.devices.drive.send(command)
        except DeviceError as err:
            # The drive task keeps sending zero; the controllers' deadman stops the wheels anyway.
            log.warning("estop_send_failed", error=str(err))

    # ------------------------------------------------------------------ state
    @property
    def state_name(self) -> str:
        return self.primitives.state_name

    @property
    def faults(self) -> dict[str, str]:
        return self.board.faults

    @property
    def mission_alive(self) -> Callable[[], bool]:
        """Whether the watchdog may ping: the service clears it when the mission task died."""
        return self.steps.mission_alive

    @mission_alive.setter
    def mission_alive(self, alive: Callable[[], bool]) -> None:
        self.steps.mission_alive = alive

    def _set_state(self, name: str, detail: str) -> None:
        log.info("mission_state", state=name, detail=detail)
        self.notifier.status(f"{name}{': ' + detail if detail else ''}")
        self._record_state(detail, name)

    def _record_state(self, detail: str, name: str | None = None) -> None:
        state = name if name is not None else self.primitives.state_name
        self.bus.publish(topics.STATE, topics.StateEvent(self.clock.now_s(), state, detail))
