"""An slcan (LAWICEL) USB-CAN adapter, emulated as a TCP server bridged to a python-can bus.

It speaks the slcan ASCII protocol (``S0``-``S9``, ``O``, ``L``, ``C``, ``V``, ``N``, ``F`` and
``t``/``T``/``r``/``R`` frames, each line ending in CR; errors are BEL), so the real python-can
slcan backend (``socket://host:port``) is tested end to end. Its controller can go bus-off
(:meth:`SlcanAdapter.bus_off`): nothing passes either way, ``F`` reports the error flags (bit 5
error passive, bit 7 bus error), and a close then open (``C``, ``O``) re-initialises the
controller, which ends the bus-off as an SJA1000's reset mode does. A dropped connection (the
USB cable pulled) is injected with :meth:`SlcanAdapter.drop_connections`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

import can

from .bus import BusPort

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------------

_SLCAN_OK = b"\r"
_SLCAN_ERROR = b"\a"
_FLAG_ERROR_PASSIVE = 0x20  # F status flags (LAWICEL CAN232/CANUSB): EPI
_FLAG_BUS_ERROR = 0x80  # BEI
_SLCAN_BITRATES = {"S0": 10_000, "S1": 20_000, "S2": 50_000, "S3": 100_000, "S4": 125_000,
                   "S5": 250_000, "S6": 500_000, "S7": 750_000, "S8": 1_000_000, "S9": 83_300}


def parse_slcan_frame(line: str) -> can.Message:
    """A ``t``/``T``/``r``/``R`` slcan line (without CR) as a message; ValueError if malformed."""
    kind = line[:1]
    id_len = {"t": 3, "r": 3, "T": 8, "R": 8}.get(kind)
    if id_len is None:
        raise ValueError(f"not an slcan frame: {line!r}")
    head = line[1:1 + id_len + 1]
    if len(head) != id_len + 1:
        raise ValueError(f"slcan frame too short: {line!r}")
    arbitration_id = int(head[:id_len], 16)
    dlc = int(head[id_len])
    if dlc > 8 or arbitration_id >= (1 << (11 if id_len == 3 else 29)):
        raise ValueError(f"slcan frame out of range: {line!r}")
    remote = kind in "rR"
    payload = line[2 + id_len:]
    if remote:
        if payload:
            raise ValueError(f"slcan remote frame with data: {line!r}")
        data = b""
    else:
        if len(payload) != 2 * dlc:
            raise ValueError(f"slcan frame: {dlc} bytes announced, {len(payload)} hex digits sent")
        data = bytes.fromhex(payload)
    return can.Message(arbitration_id=arbitration_id, is_extended_id=id_len == 8, is_remote_frame=remote,
                       dlc=dlc, data=data)


def format_slcan_frame(msg: can.Message) -> bytes:
    if msg.is_extended_id:
        head = f"{'R' if msg.is_remote_frame else 'T'}{msg.arbitration_id:08X}{msg.dlc:d}"
    else:
        head = f"{'r' if msg.is_remote_frame else 't'}{msg.arbitration_id:03X}{msg.dlc:d}"
    body = "" if msg.is_remote_frame else bytes(msg.data).hex().upper()
    return (head + body).encode("ascii") + _SLCAN_OK


class _SlcanSession(asyncio.Protocol):
    def __init__(self, adapter: SlcanAdapter) -> None:
        self._adapter = adapter
        self._buffer = bytearray()
        self.transport: asyncio.Transport | None = None
        self.is_open = False
        self.bitrate = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        self._adapter.sessions.add(self)

    def connection_lost(self, exc: Exception | None) -> None:
        self._adapter.sessions.discard(self)

    def data_received(self, data: bytes) -> None:
        self._buffer.extend(data)
        while True:
            cut = self._buffer.find(b"\r")
            if cut < 0:
                if len(self._buffer) > 64:  # no slcan line is that long: resynchronise
                    self._buffer.clear()
                    self._reply(_SLCAN_ERROR)
                return
            line = self._buffer[:cut].decode("ascii", errors="replace").strip("\n")
            del self._buffer[:cut + 1]
            self._reply(self._handle(line))

    def _reply(self, data: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(data)

    def _handle(self, line: str) -> bytes:
        if not line:
            return _SLCAN_OK
        cmd = line[0]
        if line in _SLCAN_BITRATES:
            if self.is_open:
                return _SLCAN_ERROR
            self.bitrate = _SLCAN_BITRATES[line]
            return _SLCAN_OK
        if cmd in "OL" and len(line) == 1:
            if self.bitrate == 0:
                return _SLCAN_ERROR  # real adapters refuse to open without a bitrate
            self.is_open = True
            self._adapter.reinitialise()  # leaving reset mode: a bus-off ends
            return _SLCAN_OK
        if cmd == "C" and len(line) == 1:
            self.is_open = False
            return _SLCAN_OK
        if cmd == "V":
            return b"V1013" + _SLCAN_OK
        if cmd == "N":
            return b"NMRTD" + _SLCAN_OK
        if cmd == "F":
            return f"F{self._adapter.status_flags:02X}".encode("ascii") + _SLCAN_OK
        if cmd in "tTrR":
            if not self.is_open:
                return _SLCAN_ERROR
            try:
                msg = parse_slcan_frame(line)
            except ValueError:
                self._adapter.bad_lines += 1
                return _SLCAN_ERROR
            if self._adapter.is_bus_off:
                return _SLCAN_ERROR  # the controller is off the bus: the frame cannot be queued
            self._adapter.to_bus(msg)
            return (b"Z" if msg.is_extended_id else b"z") + _SLCAN_OK
        self._adapter.bad_lines += 1
        return _SLCAN_ERROR


class SlcanAdapter:
    """A USB-CAN adapter in slcan mode, reached over TCP (``socket://host:port``)."""

    def __init__(self, bus: can.BusABC, host: str = "127.0.0.1", port: int = 0) -> None:
        self._bus = bus
        self._host = host
        self._port = port
        self._server: asyncio.Server | None = None
        self._bus_port: BusPort | None = None
        self._pump: asyncio.Task[None] | None = None
        self.sessions: set[_SlcanSession] = set()
        self.bad_lines = 0
        self.is_bus_off = False
        self.bus_offs = 0
        self.reinitialisations = 0  # opens that ended a bus-off

    @property
    def status_flags(self) -> int:
        """The ``F`` reply: bit 5 error passive (EPI) and bit 7 bus error (BEI) while bus-off."""
        return _FLAG_ERROR_PASSIVE | _FLAG_BUS_ERROR if self.is_bus_off else 0

    def bus_off(self) -> None:
        """Fault injection: the adapter's controller goes bus-off; no frame passes either way
        until a host closes and reopens the channel (``C``, ``O``)."""
        self.is_bus_off = True
        self.bus_offs += 1

    def reinitialise(self) -> None:
        if self.is_bus_off:
            self.is_bus_off = False
            self.reinitialisations += 1

    @property
    def url(self) -> str:
        assert self._server is not None
        host, port = self._server.sockets[0].getsockname()[:2]
        return f"socket://{host}:{port}"

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(lambda: _SlcanSession(self), self._host, self._port)
        self._bus_port = BusPort(self._bus, loop)
        self._pump = asyncio.create_task(self._from_bus(), name="slcan-adapter")

    async def stop(self) -> None:
        if self._pump is not None:
            self._pump.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._pump
            self._pump = None
        self.drop_connections()
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
            self._server = None
        if self._bus_port is not None:
            self._bus_port.stop_reading()
            self._bus_port = None

    def drop_connections(self) -> None:
        """Fault injection: the USB cable is pulled (every host connection is closed)."""
        for session in list(self.sessions):
            if session.transport is not None:
                session.transport.abort()

    def to_bus(self, msg: can.Message) -> None:
        try:
            self._bus.send(msg, timeout=0.01)
        except (can.CanError, OSError) as err:
            log.debug("slcan adapter: bus send failed: %s", err)

    async def _from_bus(self) -> None:
        assert self._bus_port is not None
        while True:
            item = await self._bus_port.queue.get()
            if not isinstance(item, can.Message) or item.is_error_frame or self.is_bus_off:
                continue
            line = format_slcan_frame(item)
            for session in list(self.sessions):
                if session.is_open:
                    session._reply(line)
