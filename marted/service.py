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

import structlog

from marted.clock import LoopClock
from marted.config import Config
from marted.daemon import Daemon
from marted.hal import DeviceError, MartedError, open_devices
from marted.mission import Mission
from marted.sdnotify import Notifier

log = structlog.get_logger(__name__)


async def serve(config: Config, *, start_mission: bool = True, notifier: Notifier | None = None,
                stop: asyncio.Event | None = None) -> int:
    loop = asyncio.get_running_loop()
    clock = LoopClock(loop)
    notifier = notifier or Notifier()
    stop = stop or asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    try:
        notifier.status("opening devices")
        try:
            devices = open_devices(config, clock)
            daemon = Daemon(config, devices, clock, notifier=notifier)
            notifier.status("warming compiled kernels")
            await loop.run_in_executor(None, daemon.warm_up)
            await daemon.start()
        except (DeviceError, MartedError) as err:
            log.error("startup_failed", error=str(err))
            notifier.status(f"startup failed: {err}")
            return 1
        notifier.ready("devices up, kernels warm")
        log.info("ready", backends=config.backends.model_dump())
        mission_task: asyncio.Task[object] | None = None
        if start_mission:
            mission_task = asyncio.create_task(Mission(daemon).run(), name="marted.mission")
        stopper: asyncio.Task[object] = asyncio.create_task(stop.wait(), name="marted.stop")
        waiters: set[asyncio.Task[object]] = {stopper}
        if mission_task is not None:
            waiters.add(mission_task)
        done, _ = await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
        if mission_task is not None and mission_task in done and not stop.is_set():
            log.info("mission_finished", result=str(mission_task.result()))
            notifier.status("mission finished; idle")
            await stop.wait()
        notifier.stopping()
        log.info("stopping")
        for task in (mission_task, stopper):
            if task is not None and not task.done():
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        await daemon.stop()
        log.info("stopped")
        return 0
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
        for handler in logging.getLogger().handlers:
            handler.flush()
        notifier.close()
