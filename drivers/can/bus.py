"""The CAN bus under the drive: opening a python-can bus from ``[can]``, and its reader thread.

:class:`BusPort` reads in its own thread and hands each frame to the loop with
``call_soon_threadsafe``. A failing ``recv`` (serial cable pulled, socket closed) is queued as the
exception and ends the reader, so the owner sees it exactly once and can reopen. (python-can's
Notifier is not used: on buses with a file descriptor it reads inside the loop and its errors
never reach the listeners.) On python-can's in-process ``virtual`` bus the sender hands each
frame to the loop itself, as it sends (no reader thread): a frame is then never in flight while
a virtual-time loop jumps ahead, so the simulator behind the real drivers does not depend on how
soon a thread gets the CPU (a real bus delivers a frame in a fraction of a millisecond).
"""

from __future__ import annotations

import asyncio
import contextlib
import queue
import threading
from typing import TYPE_CHECKING, Any

import can

from marted.errors import DeviceNotFound

from ..blocking import run_blocking

if TYPE_CHECKING:
    from marted.config import CanConfig

_READER_POLL_S = 0.05

_HINTS = {
    "socketcan": "bring the interface up outside the daemon (systemd-networkd [CAN] BitRate=, RestartSec=, or "
                 "`ip link set {channel} up type can bitrate {bitrate} restart-ms 100`) and check can.channel",
    "slcan": "plug in the USB-CAN adapter and set can.channel to its serial port (e.g. /dev/ttyACM0) "
             "or a socket://host:port URL",
    "virtual": "check can.channel",
    "udp_multicast": "check can.channel (a multicast group such as 239.74.163.2) and can.udp_port",
}


def open_bus(cfg: CanConfig) -> can.BusABC:
    """Open the python-can bus named by the ``[can]`` config; vendor errors become DeviceNotFound."""
    kwargs: dict[str, Any] = {"interface": cfg.interface, "channel": cfg.channel}
    if cfg.interface == "slcan":
        kwargs.update(bitrate=cfg.bitrate, sleep_after_open=cfg.slcan_sleep_after_open_s)
    elif cfg.interface == "udp_multicast":
        kwargs.update(port=cfg.udp_port)
    hint = _HINTS[cfg.interface].format(channel=cfg.channel, bitrate=cfg.bitrate)
    try:
        return can.Bus(**kwargs)
    except can.CanInterfaceNotImplementedError as err:
        raise DeviceNotFound("can", f"interface {cfg.interface!r} is not available here ({err}); {hint}") from err
    except (can.CanError, OSError, ValueError) as err:
        raise DeviceNotFound("can", f"cannot open {cfg.interface} bus {cfg.channel!r} ({err}); {hint}") from err


class _LoopDelivery(queue.Queue):  # type: ignore[type-arg]
    """A virtual bus's receive queue that hands every frame put into it straight to the loop."""

    def __init__(self, port: BusPort) -> None:
        super().__init__()
        self._port = port

    def put(self, item: can.Message, block: bool = True, timeout: float | None = None) -> None:
        if not self._port._stopping.is_set():
            self._port._put(item)


def _deliver_in_loop(bus: can.BusABC, port: BusPort) -> bool:
    """Make a python-can virtual bus hand its frames to ``port`` as they are sent; False when
    ``bus`` is no such bus (or one of another layout), which then needs a reader thread."""
    from can.interfaces import virtual

    if not isinstance(bus, virtual.VirtualBus):
        return False
    with virtual.channels_lock:
        old = getattr(bus, "queue", None)
        peers = getattr(bus, "channel", None)
        if not isinstance(old, queue.Queue) or not isinstance(peers, list):
            return False
        index = next((k for k, q in enumerate(peers) if q is old), None)
        if index is None:
            return False
        delivery = _LoopDelivery(port)
        peers[index] = delivery
        bus.queue = delivery
    while True:  # frames that arrived before the port took the bus over
        try:
            port._put(old.get_nowait())
        except queue.Empty:
            return True


class BusPort:
    """One open bus, a reader thread and the asyncio queue it fills (see the module docstring)."""

    def __init__(self, bus: can.BusABC, loop: asyncio.AbstractEventLoop) -> None:
        self.bus = bus
        self.queue: asyncio.Queue[can.Message | BaseException] = asyncio.Queue()
        self._loop = loop
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._read, name=f"can-reader {bus.channel_info}", daemon=True)
        if not _deliver_in_loop(bus, self):
            self._thread.start()

    def _read(self) -> None:
        while not self._stopping.is_set():
            try:
                msg = self.bus.recv(_READER_POLL_S)
            except Exception as err:  # any backend error ends this reader; the owner reopens
                if not self._stopping.is_set():
                    self._put(err)
                return
            if msg is not None:
                self._put(msg)

    def _put(self, item: can.Message | BaseException) -> None:
        with contextlib.suppress(RuntimeError):  # the loop closed under us: nobody is listening
            self._loop.call_soon_threadsafe(self.queue.put_nowait, item)

    def stop_reading(self) -> None:
        self._stopping.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    def close(self) -> None:
        """Stop the reader (at most one poll period, 50 ms) and shut the bus down.

        A consumer waiting on :attr:`queue` is woken with a ``ConnectionAbortedError``."""
        self.stop_reading()
        with contextlib.suppress(can.CanError, OSError):
            self.bus.shutdown()
        self.queue.put_nowait(ConnectionAbortedError("bus port closed"))


async def open_bus_async(cfg: CanConfig) -> can.BusABC:
    """:func:`open_bus` in a thread (a serial open can block); a bus opened after cancellation is closed."""
    return await run_blocking(lambda: open_bus(cfg), "can-open", on_abandon=lambda bus: bus.shutdown())
