"""The daemon as a service: devices up, kernels warm, READY, watchdog, clean SIGTERM.

systemd (Type=notify) learns READY only once every device has started and every compiled
kernel is warm, so a started unit is a rover that can drive. WATCHDOG pings come from the
watchdog task and only while the tasks are healthy (:meth:`marted.steps.DeviceSteps.watchdog`).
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

from marted.bus import Bus
from marted.clock import LoopClock
from marted.config import Config
from marted.daemon import Daemon
from marted.drivers.blocking import run_blocking
from marted.errors import DeviceError, MartedError
from marted.hal import open_devices
from marted.io import record_bus
from marted.io.recorder import Recorder
from marted.mission import Mission, MissionResult
from marted.operator.protocol import Command, Outcome, Telemetry
from marted.sdnotify import Notifier

log = structlog.get_logger(__name__)


def _open_recorder(config: Config, clock: LoopClock) -> Recorder | None:
    """The flight recorder, and the live view as its sink (the live view needs no file)."""
    if not config.recording.enabled and not config.live.enabled:
        return None
    recorder = Recorder(config, clock)
    if config.recording.enabled:
        try:
            recorder.open()
        except MartedError as err:
            # Flying without a recorder beats not flying: log it loudly and go on.
            log.error("recording_disabled", error=str(err))
            if not config.live.enabled:
                return None
    recorder.attach_structlog()
    if config.live.enabled:
        from marted.live import LiveServer

        live = LiveServer(config)
        try:
            live.start()
            recorder.add_sink(live)
            recorder.on_close(live.stop)
        except MartedError as err:
            log.error("live_view_failed", error=str(err))
    return recorder


class MissionControl:
    """The operator's commands applied to the daemon and its mission (every state handles e-stop).

    It also watches the mission task: one that died (cancelled by anything but the service's
    own stop, or ended by an error it did not expect) makes :attr:`dead` say why; the watchdog
    then stops pinging and :func:`serve` exits non-zero, so systemd restarts the daemon.
    """

    def __init__(self, daemon: Daemon, *, recording: bool = False) -> None:
        self.daemon = daemon
        self.recording = recording
        self.mission: Mission | None = None
        self.task: asyncio.Task[MissionResult] | None = None
        self.dead: str | None = None
        self.died = asyncio.Event()
        self._stopping = False
        daemon.mission_alive = lambda: self.dead is None

    def start(self) -> bool:
        if self.task is not None and not self.task.done():
            return False
        board = self.daemon.board
        if board.estopped or self.dead is not None:
            return False
        board.abort_requested = False
        board.paused = False
        self.mission = Mission(self.daemon.primitives)
        self.task = asyncio.get_running_loop().create_task(self.mission.run(), name="marted.mission")
        self.task.add_done_callback(self._mission_ended)
        return True

    def _mission_ended(self, task: asyncio.Task[MissionResult]) -> None:
        if task.cancelled():
            reason = None if self._stopping else "mission task cancelled"
        elif task.exception() is not None:
            err = task.exception()
            reason = f"mission task died: {type(err).__name__}: {err}"
        else:
            result = task.result()
            reason = f"mission {result.ended}" if result.failed else None
        if reason is None:
            return
        self.dead = reason
        self.daemon.halt()
        log.error("mission_dead", reason=reason)
        self.daemon.notifier.status(f"mission dead: {reason}")
        self.died.set()

    def on_command(self, command: Command) -> Outcome:
        d = self.daemon
        if command == Command.ESTOP:
            d.estop()
            return Outcome.ACCEPTED
        if command == Command.START:
            return Outcome.ACCEPTED if self.start() else Outcome.REFUSED
        if command == Command.PAUSE:
            d.pause()
            return Outcome.ACCEPTED
        if command == Command.RESUME:
            if d.board.estopped:
                return Outcome.REFUSED
            d.resume()
            return Outcome.ACCEPTED
        if command == Command.ABORT:
            if self.mission is None:
                return Outcome.REFUSED
            d.request_abort()  # ends the current step; the mission then ends
            return Outcome.ACCEPTED
        return Outcome.ACCEPTED  # STATUS: the link answers with telemetry

    def on_link_lost(self, silent_s: float) -> None:
        """The configured reaction to an operator link that went quiet (``operator.on_link_lost``)."""
        reaction = self.daemon.config.operator.on_link_lost
        log.warning("operator_link_lost", silent_s=round(silent_s, 1), reaction=reaction)
        if reaction == "pause":
            self.daemon.pause()
        elif reaction == "stop":
            self.daemon.request_abort()

    def telemetry(self) -> Telemetry:
        d = self.daemon
        pose = d.core.pose()
        result = self.mission.result if self.mission is not None else None
        elapsed = self.mission.elapsed_s() if self.mission is not None and self.task is not None else 0.0
        duration = d.config.mission.duration_s
        return Telemetry(
            mission_s=elapsed, state=d.state_name,
            x_m=pose.x_m if pose else 0.0, y_m=pose.y_m if pose else 0.0, yaw_rad=pose.yaw_rad if pose else 0.0,
            progress=min(1.0, elapsed / duration), loads=result.cycles if result else 0,
            pose_valid=pose is not None, estopped=d.board.estopped, paused=d.board.paused,
            recording=self.recording)

    async def cancel(self) -> None:
        self._stopping = True
        if self.task is not None and not self.task.done():
            self.task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self.task


async def _watch_link(link: Any, run: MissionControl, clock: LoopClock, timeout_s: float) -> None:
    """Apply the link-lost reaction once each time the operator goes quiet for ``timeout_s``."""
    lost = False
    while True:
        await asyncio.sleep(min(1.0, timeout_s / 4))
        heard = link.last_heard_s
        if heard is None:
            continue
        silent_s = clock.now_s() - heard
        if silent_s > timeout_s and not lost:
            lost = True
            run.on_link_lost(silent_s)
        elif silent_s <= timeout_s and lost:
            lost = False
            log.info("operator_link_restored")


async def _until_stopped(stop: asyncio.Event, work: Any) -> Any:
    """Await ``work`` unless ``stop`` is set first (SIGTERM during start-up); then cancel it."""
    task = asyncio.ensure_future(work)
    stopper = asyncio.ensure_future(stop.wait())
    try:
        await asyncio.wait({task, stopper}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        stopper.cancel()
    if not task.done():
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        raise _Stopped
    return task.result()


class _Stopped(Exception):
    """SIGTERM/SIGINT came before start-up finished."""


async def serve(config: Config, *, start_mission: bool = True, notifier: Notifier | None = None,
                stop: asyncio.Event | None = None,
                on_ready: Callable[[Daemon, Any], None] | None = None) -> int:
    """Run the daemon until SIGTERM/SIGINT (or ``stop``); ``on_ready(daemon, link)`` after READY.

    Returns 0 for a requested stop, 1 when start-up fails (a device, the operator link when it
    is enabled: autonomy never starts without its e-stop) or the mission task dies.
    """
    loop = asyncio.get_running_loop()
    clock = LoopClock(loop)
    notifier = notifier or Notifier()
    stop = stop or asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    recorder = None
    daemon: Daemon | None = None
    link = None
    try:
        notifier.status("opening devices")
        recorder = _open_recorder(config, clock)
        run: MissionControl | None = None
        try:
            devices = open_devices(config, clock)
            bus = Bus()
            if recorder is not None:
                record_bus.attach(bus, recorder)
            daemon = Daemon(config, devices, clock, notifier=notifier, bus=bus)
            notifier.status("warming compiled kernels")
            # In a daemon thread: a stop during start-up need not wait for the compiler.
            await _until_stopped(stop, run_blocking(daemon.warm_up, "marted-warm-up"))
            notifier.status("starting devices")
            await _until_stopped(stop, daemon.start())
            run = MissionControl(daemon, recording=recorder is not None)
            if config.operator.enabled:
                from marted.operator.link import OperatorLink

                link = OperatorLink(config, clock, run.on_command, run.telemetry)
                try:
                    await _until_stopped(stop, link.start())
                except MartedError as err:
                    link = None
                    raise MartedError(f"operator link: {err}") from err
        except _Stopped:
            log.info("stopped_during_startup")
            return 0
        except (DeviceError, MartedError) as err:
            log.error("startup_failed", error=str(err))
            notifier.status(f"startup failed: {err}")
            return 1
        notifier.ready("devices up, kernels warm")
        log.info("ready", backends=config.backends.model_dump(), operator=link is not None)
        side: list[asyncio.Task[None]] = []
        if link is not None:
            side.append(asyncio.create_task(link.run_telemetry(), name="marted.telemetry"))
            side.append(asyncio.create_task(_watch_link(link, run, clock, config.operator.link_timeout_s),
                                            name="marted.link_watch"))
        if on_ready is not None:
            on_ready(daemon, link)
        # With an operator link the command center says when the run starts; without one the
        # mission starts as soon as the daemon is ready.
        if start_mission and link is None:
            run.start()
        died = asyncio.ensure_future(run.died.wait())
        stopped = asyncio.ensure_future(stop.wait())
        await asyncio.wait({died, stopped}, return_when=asyncio.FIRST_COMPLETED)
        died.cancel()
        stopped.cancel()
        notifier.stopping()
        log.info("stopping", reason=run.dead or "stop requested")
        await run.cancel()
        for task in side:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        return 1 if run.dead is not None else 0
    finally:
        if link is not None:
            await link.stop()
        if daemon is not None:
            await daemon.stop()
            log.info("stopped")
        if recorder is not None:
            recorder.close()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
        for handler in logging.getLogger().handlers:
            with contextlib.suppress(ValueError, OSError):  # a stream closed under us: nothing to flush
                handler.flush()
        notifier.close()
