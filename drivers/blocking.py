"""Run one blocking vendor call (open a serial port, wait for a USB attach) off the event loop.

A short-lived daemon thread per call rather than the loop's default executor: the executor's
worker threads outlive the call and would stay behind after a driver has stopped. If the
awaiting task is cancelled, the call still completes in its thread and ``on_abandon`` receives
its result (for example to close a bus that was opened too late to be used).
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


async def run_blocking(fn: Callable[[], T], name: str, on_abandon: Callable[[T], object] | None = None) -> T:
    loop = asyncio.get_running_loop()
    future: asyncio.Future[T] = loop.create_future()

    def deliver(result: T | None, error: BaseException | None) -> None:
        if future.cancelled():
            if error is None and on_abandon is not None:
                on_abandon(result)  # type: ignore[arg-type]
            return
        if error is not None:
            future.set_exception(error)
        else:
            future.set_result(result)  # type: ignore[arg-type]

    def target() -> None:
        try:
            result = fn()
        except BaseException as err:  # handed to the awaiting task, not lost in the thread
            loop.call_soon_threadsafe(deliver, None, err)
        else:
            loop.call_soon_threadsafe(deliver, result, None)

    threading.Thread(target=target, name=name, daemon=True).start()
    return await future
