"""The command-center side of the operator link (used by ``marted operator``).

A command is resent, each time with a fresh counter, until the rover's authenticated ACK for
that counter arrives or the retries run out. Frames from the rover pass the same
authentication and replay checks as the rover applies to commands.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncGenerator, Callable
from dataclasses import dataclass

import structlog

from marted.operator import protocol as p

log = structlog.get_logger(__name__)


class OperatorTimeout(p.OperatorError):
    """The rover did not answer."""


@dataclass(frozen=True, slots=True)
class Ack:
    command: p.Command
    outcome: p.Outcome
    state: str
    attempts: int


class _ClientProtocol(asyncio.DatagramProtocol):
    def __init__(self, key: bytes, guard: p.ReplayGuard, wall: Callable[[], float]) -> None:
        self._key = key
        self._guard = guard
        self._wall = wall
        self.frames: asyncio.Queue[p.Frame] = asyncio.Queue()
        self.rejected = 0

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            frame = p.decode(self._key, data)
            if frame.kind is p.Kind.COMMAND:
                raise p.FrameRejected("garbage", "command frame sent to the operator")
            self._guard.check(frame.counter, self._wall())
        except p.FrameRejected as err:
            self.rejected += 1
            log.warning("rover datagram rejected", reason=err.reason, detail=str(err))
            return
        self._guard.accept(frame.counter)
        self.frames.put_nowait(frame)


class OperatorClient:
    def __init__(self, host: str, port: int, key: bytes, *, max_clock_skew_s: float = 30.0,
                 wall_clock: Callable[[], float] = time.time) -> None:
        self._addr = (host, port)
        self._key = key
        self._wall = wall_clock
        self._counters = p.CounterSource()
        self._guard = p.ReplayGuard(max_clock_skew_s)
        self._transport: asyncio.DatagramTransport | None = None
        self._proto: _ClientProtocol | None = None

    async def __aenter__(self) -> OperatorClient:
        loop = asyncio.get_running_loop()
        try:
            transport, proto = await loop.create_datagram_endpoint(
                lambda: _ClientProtocol(self._key, self._guard, self._wall), remote_addr=self._addr)
        except OSError as err:
            raise p.OperatorError(f"cannot reach {self._addr[0]}:{self._addr[1]}: {err.strerror or err}") from err
        self._transport, self._proto = transport, proto
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def _queue(self) -> asyncio.Queue[p.Frame]:
        if self._proto is None:
            raise p.OperatorError("client not open (use 'async with')")
        return self._proto.frames

    async def send(self, command: p.Command, *, retries: int = 3, timeout_s: float = 0.5) -> Ack:
        """Send ``command`` until acknowledged; raises :class:`OperatorTimeout` otherwise."""
        queue = self._queue()
        assert self._transport is not None
        loop = asyncio.get_running_loop()
        for attempt in range(1, retries + 2):
            counter = self._counters.next(self._wall())
            self._transport.sendto(p.encode_command(self._key, counter, command))
            deadline = loop.time() + timeout_s
            while (left := deadline - loop.time()) > 0:
                try:
                    frame = await asyncio.wait_for(queue.get(), left)
                except TimeoutError:
                    break
                # Telemetry and late ACKs of earlier tries are not what we wait for: dropped.
                if frame.kind is p.Kind.ACK and frame.acked_counter == counter and frame.outcome is not None:
                    return Ack(command, frame.outcome, frame.state, attempt)
        raise OperatorTimeout(f"no answer from {self._addr[0]}:{self._addr[1]} to {command.name.lower()} "
                              f"after {retries + 1} tries")

    async def telemetry(self) -> AsyncGenerator[p.Telemetry, None]:
        """Telemetry frames as they arrive (ACKs are skipped)."""
        queue = self._queue()
        while True:
            frame = await queue.get()
            if frame.telemetry is not None:
                yield frame.telemetry

    @property
    def rejected(self) -> int:
        return self._proto.rejected if self._proto is not None else 0
