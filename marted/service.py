"""The daemon as a service: devices up, kernels warm, READY, watchdog, clean SIGTERM.

systemd (Type=notify) learns READY only once every device has started and every compiled
kernel is warm, so a started unit is a rover that can drive. WATCHDOG pings come from the
watchdog task and only while the tasks are healthy (:meth:`marted.daemon.Daemon._watchdog_step`).
SIGTERM or SIGINT stops the mission, sends zero to the wheels, parks the gimbal and flushes
the logs before the process exits 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from collections.abc import Callable
from typing import Any

import structlog

from marted.clock import LoopClock
from marted.config import Config
from marted.daemon import Daemon
from marted.hal import DeviceError, MartedError, open_devices
from marted.io.recorder import Recorder
from marted.mission import Mission, MissionResult
from marted.operator.protocol import Command, Outcome, Telemetry
from marted.sdnotify import Notifier

log = structlog.get_logger(__name__)


def _open_recorder(config: Config, clock: LoopClock) -> Recorder | None:
    if not config.recording.enabled:
        return None
    recorder = Recorder(config, clock)
    try:
        recorder.open()
    except MartedError as err:
        # Flying without a recorder beats not flying: log it loudly and go on.
        log.error("recording_disabled", error=str(err))
        return None
    recorder.attach_structlog()
    if config.live.enabled:
        from marted.live import LiveServer

        live = LiveServer(config)
        try:
            live.start()
            recorder.add_sink(live)
        except MartedError as err:
            log.error("live_view_failed", error=str(err))
    return recorder


class MissionControl:
    """The operator's commands applied to the daemon and its mission (every state handles e-stop)."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        self.mission: Mission | None = None
        self.task: asyncio.Task[MissionResult] | None = None

    def start(self) -> bool:
        if self.task is not None and not self.task.done():
            return False
        if self.daemon.estopped:
            return False
        self.mission = Mission(self.daemon)
        self.task = asyncio.get_running_loop().create_task(self.mission.run(), name="marted.mission")
        return True

    def on_command(self, command: Command) -> Outcome:
        d = self.daemon
        if command == Command.ESTOP:
            d.estop()
            return Outcome.ACCEPTED
        if command == Command.START:
            return Outcome.ACCEPTED if self.start() else Outcome.REFUSED
        if command == Command.PAUSE:
            d.paused = True
            return Outcome.ACCEPTED
        if command == Command.RESUME:
            if d.estopped:
                return Outcome.REFUSED
            d.paused = False
            return Outcome.ACCEPTED
        if command == Command.ABORT:
            if self.mission is None:
                return Outcome.REFUSED
            self.mission.aborted = True
            d.paused = True  # interrupts the current step; the mission then ends
            return Outcome.ACCEPTED
        return Outcome.ACCEPTED  # STATUS: the link answers with telemetry

    def telemetry(self) -> Telemetry:
        d = self.daemon
        pose = d.tracker.pose()
        result = self.mission.result if self.mission is not None else None
        elapsed = self.mission.elapsed_s() if self.mission is not None and self.task is not None else 0.0
        duration = d.config.mission.duration_s
        return Telemetry(
            mission_s=elapsed, state=d.state_name,
            x_m=pose.x_m if pose else 0.0, y_m=pose.y_m if pose else 0.0, yaw_rad=pose.yaw_rad if pose else 0.0,
            progress=min(1.0, elapsed / duration), loads=result.cycles if result else 0,
            pose_valid=pose is not None, estopped=d.estopped, paused=d.paused,
            recording=d.recorder is not None)

    async def cancel(self) -> None:
        if self.task is not None and not self.task.done():
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self.task


async def serve(config: Config, *, start_mission: bool = True, notifier: Notifier | None = None,
                stop: asyncio.Event | None = None,
                on_ready: Callable[[Daemon, Any], None] | None = None) -> int:
    """Run the daemon until SIGTERM/SIGINT (or ``stop``); ``on_ready(daemon, link)`` after READY."""
    loop = asyncio.get_running_loop()
    clock = LoopClock(loop)
    notifier = notifier or Notifier()
    stop = stop or asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    try:
        notifier.status("opening devices")
        recorder = _open_recorder(config, clock)
        try:
            devices = open_devices(config, clock)
            daemon = Daemon(config, devices, clock, notifier=notifier, recorder=recorder)
            notifier.status("warming compiled kernels")
            await loop.run_in_executor(None, daemon.warm_up)
            await daemon.start()
        except (DeviceError, MartedError) as err:
            log.error("startup_failed", error=str(err))
            notifier.status(f"startup failed: {err}")
            return 1
        run = MissionControl(daemon)
        link = None
        if config.operator.enabled:
            from marted.operator.link import OperatorLink

            link = OperatorLink(config, clock, run.on_command, run.telemetry)
            try:
                await link.start()
            except MartedError as err:
                log.error("operator_link_failed", error=str(err))
                link = None
        notifier.ready("devices up, kernels warm")
        log.info("ready", backends=config.backends.model_dump(), operator=link is not None)
        telemetry = asyncio.create_task(link.run_telemetry(), name="marted.telemetry") if link else None
        if on_ready is not None:
            on_ready(daemon, link)
        # With an operator link the command center says when the run starts; without one the
        # mission starts as soon as the daemon is ready.
        if start_mission and link is None:
            run.start()
        await stop.wait()
        notifier.stopping()
        log.info("stopping")
        await run.cancel()
        if telemetry is not None:
            telemetry.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await telemetry
        if link is not None:
            await link.stop()
        await daemon.stop()
        log.info("stopped")
        return 0
    finally:
        if recorder is not None:
            recorder.close()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
        for handler in logging.getLogger().handlers:
            handler.flush()
        notifier.close()
