"""The command-center side of the operator link (used by ``marted operator``).

The client opens a session with a HELLO and sends its commands in it, each try with the next
counter, until the rover's authenticated ACK for that counter arrives or the tries run out. A
CHALLENGE that answers one of its outstanding commands (the rover restarted, or forgot the
session) makes it adopt the new session and resend at once, so an e-stop costs one extra round
trip, never a timeout. Frames from the rover must carry the current session and a rover counter
above the last one seen; anything else is dropped and counted. No clock is compared.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncGenerator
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
    attempts: int  # command datagrams sent, the acknowledged one included
    sessions_opened: int = 0  # HELLO or CHALLENGE round trips this command needed


class _ClientProtocol(asyncio.DatagramProtocol):
    """Authenticates the rover's frames and keeps those of the current session, in order."""

    def __init__(self, key: bytes) -> None:
        self._key = key
        self.session = 0
        self.last_rx = 0
        self.nonce = 0  # of the outstanding HELLO, 0 when none
        self.outstanding: set[int] = set()  # counters sent in this session and not yet acknowledged
        self.frames: asyncio.Queue[p.Frame] = asyncio.Queue()
        self.rejected = 0

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            frame = p.decode(self._key, data)
            if frame.kind in (p.Kind.COMMAND, p.Kind.HELLO):
                raise p.FrameRejected("garbage", f"{frame.kind.name.lower()} frame sent to the operator")
            if frame.kind is p.Kind.CHALLENGE:
                self._check_challenge(frame)
            elif frame.session != self.session or self.session == 0:
                raise p.FrameRejected("unknown_session", f"session {frame.session:08x}")
            elif frame.counter <= self.last_rx:
                raise p.FrameRejected("replayed", f"counter {frame.counter} not above {self.last_rx}")
        except p.FrameRejected as err:
            self.rejected += 1
            log.warning("rover datagram rejected", reason=err.reason, detail=str(err))
            return
        if frame.kind is p.Kind.CHALLENGE:
            self.session, self.nonce = frame.session, 0
            self.outstanding.clear()
        self.last_rx = frame.counter
        self.frames.put_nowait(frame)

    def _check_challenge(self, frame: p.Frame) -> None:
        if frame.session == self.session:
            raise p.FrameRejected("replayed", "challenge for the session in use")
        answers_hello = self.nonce != 0 and (frame.echo_session, frame.echo) == (0, self.nonce)
        answers_command = (self.session != 0 and frame.echo_session == self.session
                           and frame.echo in self.outstanding)
        if not (answers_hello or answers_command):
            raise p.FrameRejected("unsolicited", "challenge answering nothing this client sent")


class OperatorClient:
    def __init__(self, host: str, port: int, key: bytes) -> None:
        self._addr = (host, port)
        self._key = key
        self._counter = 0
        self._transport: asyncio.DatagramTransport | None = None
        self._proto: _ClientProtocol | None = None

    async def __aenter__(self) -> OperatorClient:
        loop = asyncio.get_running_loop()
        try:
            transport, proto = await loop.create_datagram_endpoint(
                lambda: _ClientProtocol(self._key), remote_addr=self._addr)
        except OSError as err:
            raise p.OperatorError(f"cannot reach {self._addr[0]}:{self._addr[1]}: {err.strerror or err}") from err
        self._transport, self._proto = transport, proto
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def _open_proto(self) -> _ClientProtocol:
        if self._proto is None or self._transport is None:
            raise p.OperatorError("client not open (use 'async with')")
        return self._proto

    @property
    def session(self) -> int:
        """The session in use (0 before the first CHALLENGE)."""
        return self._proto.session if self._proto is not None else 0

    async def send(self, command: p.Command, *, retries: int = 3, timeout_s: float = 0.5) -> Ack:
        """Send ``command`` until acknowledged (opening a session first when there is none);
        raises :class:`OperatorTimeout` after ``retries + 1`` tries without an answer."""
        proto = self._open_proto()
        assert self._transport is not None
        loop = asyncio.get_running_loop()
        timeouts = attempts = opened = sent = 0
        proto.outstanding.clear()
        while timeouts <= retries:
            if proto.session == 0 or self._counter >= p.COUNTER_MAX:
                proto.session, proto.outstanding = 0, set()
                proto.nonce = proto.nonce or p.new_nonce()
                self._transport.sendto(p.encode_hello(self._key, proto.nonce))
            else:
                self._counter += 1
                counter = self._counter
                proto.outstanding.add(counter)
                self._transport.sendto(p.encode_command(self._key, proto.session, counter, command))
                attempts += 1
            sent += 1
            frame = await self._answer(proto, loop.time() + timeout_s)
            if frame is None:
                timeouts += 1
            elif frame.kind is p.Kind.CHALLENGE:
                # A new session: the next datagram (the command, counter 1) goes out at once.
                self._counter = 0
                opened += 1
                if opened > retries + 2:
                    break
            else:
                assert frame.outcome is not None
                proto.outstanding.clear()
                return Ack(command, frame.outcome, frame.state, attempts, opened)
        raise OperatorTimeout(f"no answer from {self._addr[0]}:{self._addr[1]} to {command.name.lower()} "
                              f"after {sent} tries")

    async def _answer(self, proto: _ClientProtocol, deadline_s: float) -> p.Frame | None:
        """The CHALLENGE, or the ACK of a try of this command, that arrives before the deadline."""
        loop = asyncio.get_running_loop()
        while (left_s := deadline_s - loop.time()) > 0:
            try:
                frame = await asyncio.wait_for(proto.frames.get(), left_s)
            except TimeoutError:
                return None
            # Telemetry and late ACKs of earlier commands are not what we wait for: dropped.
            if frame.kind is p.Kind.CHALLENGE:
                return frame
            if frame.kind is p.Kind.ACK and frame.acked_counter in proto.outstanding:
                return frame
        return None

    async def telemetry(self) -> AsyncGenerator[p.Telemetry, None]:
        """Telemetry frames as they arrive (ACKs are skipped)."""
        queue = self._open_proto().frames
        while True:
            frame = await queue.get()
            if frame.telemetry is not None:
                yield frame.telemetry

    @property
    def rejected(self) -> int:
        return self._proto.rejected if self._proto is not None else 0
