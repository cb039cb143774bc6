"""The rover side of the operator link: an asyncio UDP endpoint.

UDP: each command and telemetry report is one self-contained authenticated datagram, so there
is no connection to lose over the arena's radio before an e-stop, and every byte counts in the
competition. The client resends until the ACK comes, and answers a CHALLENGE (rover restarted)
by resending at once in the session it opens. Commands reach the daemon's callback the moment
the datagram is read, on the loop thread without queueing (an e-stop before anything else).
Telemetry goes to the last authenticated sender every ``operator.telemetry_period_ms``; every
byte sent counts against ``operator.budget_bytes_per_min`` over a sliding minute. Rejected
datagrams are counted by reason and logged at most once a second per reason; they never stop
the link. Sessions live in memory: nothing is stored, no wall clock is read.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import socket
from collections.abc import Callable
from dataclasses import dataclass

import structlog

from marted.clock import Clock
from marted.config import Config, state_path
from marted.operator import protocol as p

log = structlog.get_logger(__name__)

CommandHandler = Callable[[p.Command], p.Outcome]
TelemetrySource = Callable[[], p.Telemetry]

# Bytes per minute kept free of telemetry so that acks to a burst of commands still fit.
ACK_RESERVE_FRAMES = 8
BUDGET_WINDOW_S = 60.0
RECEIVE_BUFFER_BYTES = 1 << 20


@dataclass(frozen=True, slots=True)
class LinkStats:
    accepted: int
    rejected: dict[str, int]
    bytes_sent: int  # wire bytes (payload + IPv4/UDP headers)
    telemetry_sent: int
    telemetry_skipped: int
    acks_dropped: int  # ACKs and CHALLENGEs the budget had no room for
    operator: tuple[str, int] | None
    challenges_sent: int = 0


class _Budget:
    """Wire bytes sent over the last minute, on the injected clock."""

    def __init__(self, clock: Clock, budget_bytes: int) -> None:
        self._clock = clock
        self.budget_bytes = budget_bytes
        self._sent: collections.deque[tuple[float, int]] = collections.deque()
        self._sum = 0

    def used(self) -> int:
        horizon = self._clock.now_s() - BUDGET_WINDOW_S
        while self._sent and self._sent[0][0] <= horizon:
            self._sum -= self._sent.popleft()[1]
        return self._sum

    def fits(self, wire_bytes: int, reserve: int = 0) -> bool:
        return self.used() + wire_bytes <= self.budget_bytes - reserve

    def spend(self, wire_bytes: int) -> None:
        self._sent.append((self._clock.now_s(), wire_bytes))
        self._sum += wire_bytes


class OperatorLink(asyncio.DatagramProtocol):
    """Receives operator commands, answers with ACKs and streams telemetry within the budget."""

    def __init__(
        self,
        config: Config,
        clock: Clock,
        on_command: CommandHandler,
        telemetry: TelemetrySource,
        *,
        key: bytes | None = None,
        sessions: p.SessionTable | None = None,
    ) -> None:
        self._cfg = config.operator
        self._config = config
        self._clock = clock
        self._on_command = on_command
        self._telemetry = telemetry
        self._key = key
        self._sessions = sessions if sessions is not None else p.SessionTable()
        self._budget = _Budget(clock, self._cfg.budget_bytes_per_min)
        self._ack_reserve = ACK_RESERVE_FRAMES * (p.FRAME_BYTES[p.Kind.ACK] + p.WIRE_OVERHEAD_BYTES)
        self._transport: asyncio.DatagramTransport | None = None
        self._closed: asyncio.Future[None] | None = None
        # Where telemetry goes: the address and session of the last accepted command.
        self._operator: tuple[str, int] | None = None
        self._operator_session: p.Session | None = None
        self._accepted = 0
        self._rejected: collections.Counter[str] = collections.Counter()
        self._last_reject_log_s: dict[str, float] = {}
        self._bytes_sent = 0
        self._telemetry_sent = 0
        self._telemetry_skipped = 0
        self._acks_dropped = 0
        self._challenges_sent = 0
        # When the last authenticated datagram came (shared clock); None before the first.
        self.last_heard_s: float | None = None

    # -- lifecycle ---------------------------------------------------------------------------

    async def start(self) -> None:
        """Load the key (unless given) and bind."""
        if self._key is None:
            self._key = p.load_key(state_path(self._config, self._cfg.key_path))
        loop = asyncio.get_running_loop()
        try:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: self, local_addr=(self._cfg.host, self._cfg.port))
        except OSError as err:
            raise p.OperatorError(f"cannot bind the operator link to {self._cfg.host}:{self._cfg.port}: "
                                  f"{err.strerror or err}") from err
        self._transport = transport
        sock = transport.get_extra_info("socket")
        with contextlib.suppress(OSError):
            # A deep receive queue: a flood of junk must not make the kernel drop an e-stop.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
        log.info("operator link listening", address=self.address)

    async def stop(self) -> None:
        """Close the socket and wait until it is closed (the port can be bound again at once)."""
        if self._transport is not None:
            self._closed = asyncio.get_running_loop().create_future()
            self._transport.close()
            self._transport = None
            await self._closed

    def connection_lost(self, exc: Exception | None) -> None:
        if self._closed is not None and not self._closed.done():
            self._closed.set_result(None)

    async def __aenter__(self) -> OperatorLink:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    @property
    def address(self) -> tuple[str, int]:
        if self._transport is None:
            raise p.OperatorError("the operator link is not running")
        host, port = self._transport.get_extra_info("sockname")[:2]
        return str(host), int(port)

    def stats(self) -> LinkStats:
        return LinkStats(self._accepted, dict(self._rejected), self._bytes_sent, self._telemetry_sent,
                         self._telemetry_skipped, self._acks_dropped, self._operator, self._challenges_sent)

    async def run_telemetry(self) -> None:
        """Send one telemetry frame every period until cancelled (a daemon task)."""
        period_s = self._cfg.telemetry_period_ms / 1000.0
        next_s = self._clock.now_s() + period_s
        while True:
            await asyncio.sleep(max(0.0, next_s - self._clock.now_s()))
            next_s += period_s
            self.send_telemetry()

    def send_telemetry(self) -> bool:
        """Send the current telemetry to the operator now; False when there is no operator yet
        or the budget has no room (the frame is skipped and counted)."""
        session = self._operator_session
        if self._operator is None or session is None or self._transport is None or self._key is None:
            return False
        current = self._current_telemetry()
        if current is None:
            self._telemetry_skipped += 1
            return False
        frame = p.encode_telemetry(self._key, session.id, session.next_tx(), current)
        if not self._send(frame, self._operator, reserve=self._ack_reserve):
            self._telemetry_skipped += 1
            return False
        self._telemetry_sent += 1
        return True

    def _current_telemetry(self) -> p.Telemetry | None:
        try:
            return self._telemetry()
        except Exception:
            log.exception("operator telemetry source failed")
            return None

    # -- datagrams ---------------------------------------------------------------------------

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        assert self._key is not None
        try:
            frame = p.decode(self._key, data)
            if frame.kind is p.Kind.HELLO:
                self._challenge(addr, (0, frame.nonce), p.Reason.HELLO)
                return
            if frame.kind is not p.Kind.COMMAND or frame.command is None:
                raise p.FrameRejected("garbage", f"{frame.kind.name.lower()} frame sent to the rover")
            session = self._sessions.get(frame.session)
            if session is None:
                self._challenge(addr, (frame.session, frame.counter), p.Reason.UNKNOWN_SESSION)
                raise p.FrameRejected("unknown_session", f"session {frame.session:08x} not opened since start")
            estop = frame.command is p.Command.ESTOP
            # An authenticated e-stop in a session this rover opened is never refused, whatever
            # its counter: a replayed one can only stop the rover again.
            if frame.counter <= session.last_rx and not estop:
                self._challenge(addr, (frame.session, frame.counter), p.Reason.REPLAYED)
                raise p.FrameRejected("replayed", f"counter {frame.counter} not above {session.last_rx}")
        except p.FrameRejected as err:
            self._reject(err, addr)
            return
        self._sessions.accept(session, frame.counter)
        self.last_heard_s = self._clock.now_s()
        self._accepted += 1
        self._operator = (addr[0], addr[1])
        self._operator_session = session
        command = frame.command
        if command is p.Command.STATUS:
            outcome = p.Outcome.ACCEPTED
        else:
            # Straight to the daemon, before anything else is scheduled: this is the e-stop path.
            try:
                outcome = self._on_command(command)
            except Exception:
                log.exception("operator command handler failed", command=command.name.lower())
                outcome = p.Outcome.REFUSED
        log.info("operator command", command=command.name.lower(), outcome=outcome.name.lower(), peer=addr[0])
        current = self._current_telemetry()
        state = current.state if current is not None else "other"
        ack = p.encode_ack(self._key, session.id, session.next_tx(), frame.counter, outcome, state)
        if not self._send(ack, addr):
            self._acks_dropped += 1
        if command is p.Command.STATUS:
            self.send_telemetry()

    def _challenge(self, addr: tuple[str, int], request: p.RequestKey, reason: p.Reason) -> None:
        """Answer an authenticated HELLO, or a command the rover cannot take, with a session."""
        assert self._key is not None
        session = self._sessions.offer(request)
        frame = p.encode_challenge(self._key, session.id, session.next_tx(), request[0], request[1], reason)
        if self._send(frame, addr):
            self._challenges_sent += 1
        else:
            self._acks_dropped += 1

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable from an operator that went away: telemetry simply goes nowhere.
        log.debug("operator link socket error", error=str(exc))

    def _send(self, frame: bytes, addr: tuple[str, int], reserve: int = 0) -> bool:
        wire = len(frame) + p.WIRE_OVERHEAD_BYTES
        if self._transport is None or not self._budget.fits(wire, reserve):
            return False
        self._transport.sendto(frame, addr)
        self._budget.spend(wire)
        self._bytes_sent += wire
        return True

    def _reject(self, err: p.FrameRejected, addr: tuple[str, int]) -> None:
        self._rejected[err.reason] += 1
        now = self._clock.now_s()
        if now - self._last_reject_log_s.get(err.reason, -1e9) >= 1.0:
            self._last_reject_log_s[err.reason] = now
            log.warning("operator datagram rejected", reason=err.reason, detail=str(err), peer=addr[0],
                        count=self._rejected[err.reason])
