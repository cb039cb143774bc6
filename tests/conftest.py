"""Test tiers and system health.

* ``tests/unit``: pure algorithms, no I/O.
* ``tests/protocol``: real drivers against emulators over real sockets, ptys and buses.
* ``tests/sim``: the whole daemon on simulated hardware in virtual time.
* ``tests/hil``: real devices; skipped unless named with ``--hil`` (see tests/hil/README.md).

An autouse fixture fails any test that leaves threads or asyncio tasks behind.
"""

from __future__ import annotations

import asyncio
import threading
import time

import pytest


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("marted hardware-in-loop")
    group.addoption("--hil", action="store_true", help="run hardware-in-loop tests against real devices")
    group.addoption("--hil-lidar", metavar="HOST:PORT", default="192.168.0.10:10940",
                    help="Hokuyo UTM-30LX-EW address for --hil")
    group.addoption("--hil-can", metavar="INTERFACE:CHANNEL", default="socketcan:can0",
                    help="python-can bus for --hil, e.g. socketcan:can0 or slcan:/dev/ttyACM0")
    group.addoption("--hil-imu", metavar="SERIAL", default="-1", help="Phidget 1044 serial (-1: any)")
    group.addoption("--hil-servo", metavar="SERIAL", default="-1",
                    help="Phidget servo board serial (-1: any)")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hil"):
        return
    skip = pytest.mark.skip(reason="hardware-in-loop: run with --hil and the device addresses")
    for item in items:
        if "hil" in item.keywords:
            item.add_marker(skip)


# Threads that outlive a test by design: the event loop's default-executor workers (named
# asyncio_N, shut down with their loop) and threads libraries start once per process.
_PERSISTENT_THREAD_PREFIXES = ("asyncio_", "PhidgetThread", "Numba", "tbb")


def _own_threads() -> set[threading.Thread]:
    return {t for t in threading.enumerate() if t is not threading.main_thread() and t.is_alive()
            and not t.name.startswith(_PERSISTENT_THREAD_PREFIXES) and not t.daemon}


@pytest.fixture(autouse=True)
def _check_system_health() -> object:
    before = _own_threads()
    yield
    deadline = time.monotonic() + 2.0
    leaked = _own_threads() - before
    while leaked and time.monotonic() < deadline:
        time.sleep(0.02)
        leaked = _own_threads() - before
    assert not leaked, f"test leaked threads: {sorted(t.name for t in leaked)}"
    try:
        loop = asyncio.get_running_loop()
    except RuntimeError:
        loop = None
    if loop is not None:
        pending = [t for t in asyncio.all_tasks(loop) if t is not asyncio.current_task(loop)]
        assert not pending, f"test leaked asyncio tasks: {pending}"


@pytest.fixture(autouse=True)
async def _check_asyncio_tasks() -> object:
    """For async tests: no task may outlive the test body."""
    yield
    current = asyncio.current_task()
    pending = [t for t in asyncio.all_tasks() if t is not current and not t.done()]
    for t in pending:
        t.cancel()
    assert not pending, f"test leaked asyncio tasks: {[t.get_name() for t in pending]}"
