"""The operator link's wire format: framing, HMAC-SHA256 authentication, sessions, replay checks.

Every frame is one UDP datagram (big-endian)::

    magic "MT" | version u8 = 2 | kind u8 | session u32 | counter u32 | body | tag 16 B

* HELLO (client, session 0): ``nonce u64``. CHALLENGE (rover): ``echo session u32 | echo u64 |
  reason u8`` opens a fresh random session; it echoes the HELLO's nonce, or the session and
  counter of a command it refused (unknown or ended session, counter not above the last).
* COMMAND ``command u8``; ACK ``acked counter u32 | result u8 | state u8``; TELEMETRY ``mission
  ms u32 | state u8 | flags u8 | x, y mm i16 | yaw cdeg i16 | progress per mille u16 | loads u8``.
* Counters start at 1 in each session and only increase, per sender; sessions live in memory
  only (a restarted rover knows no captured frame); no clock is compared.
* ``tag``: HMAC-SHA256 of all before it, truncated to 128 bits (RFC 2104 section 5), kind byte
  included; a frame that does not parse and authenticate raises :class:`FrameRejected`.
"""

from __future__ import annotations

import collections
import enum
import hashlib
import hmac
import math
import os
import secrets
import stat
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from marted.errors import BadInput, MartedError

MAGIC = b"MT"
VERSION = 2
TAG_BYTES = 16
KEY_MIN_BYTES = 32
# IPv4 (20) + UDP (8): what every datagram costs on the wire besides its payload.
WIRE_OVERHEAD_BYTES = 28
COUNTER_MAX = 0xFFFF_FFFF  # a sender that reaches it opens a new session

_HEADER = struct.Struct(">2sBBII")
_COMMAND = struct.Struct(">B")
_ACK = struct.Struct(">IBB")
_TELEMETRY = struct.Struct(">IBBhhhHB")
_HELLO = struct.Struct(">Q")
_CHALLENGE = struct.Struct(">IQB")


class Kind(enum.IntEnum):
    COMMAND = 1
    ACK = 2
    TELEMETRY = 3
    HELLO = 4
    CHALLENGE = 5


class Command(enum.IntEnum):
    START = 1
    PAUSE = 2
    RESUME = 3
    ABORT = 4
    ESTOP = 5
    STATUS = 6  # asks for an immediate telemetry frame


class Outcome(enum.IntEnum):
    """What the rover did with a command (the daemon's callback decides)."""

    ACCEPTED = 0
    REFUSED = 1  # valid and authentic, but not possible in the current state


class Reason(enum.IntEnum):
    """Why the rover sent a CHALLENGE."""

    HELLO = 0  # the answer to a HELLO
    UNKNOWN_SESSION = 1  # a command in a session this rover did not open since it started
    REPLAYED = 2  # a command whose counter is not above the session's last


# Mission states by wire code (marted.mission names); anything else travels as "other".
STATES: tuple[str, ...] = (
    "idle", "starting", "zero_gyro", "localize", "face_obstacles", "face_start", "sweep", "plan", "drive",
    "recalibrate", "dig", "dump", "safe_stop", "recover", "paused", "aborted", "estop", "done",
    # Appended: codes of the states above never change.
    "align", "approach", "back_up", "interrupted", "failed",
)
OTHER_STATE = 255
_STATE_CODES = {name: i for i, name in enumerate(STATES)}

FLAG_POSE_VALID = 0x01
FLAG_ESTOPPED = 0x02
FLAG_PAUSED = 0x04
FLAG_RECORDING = 0x08

_BODY = {Kind.COMMAND: _COMMAND, Kind.ACK: _ACK, Kind.TELEMETRY: _TELEMETRY, Kind.HELLO: _HELLO,
         Kind.CHALLENGE: _CHALLENGE}
FRAME_BYTES = {k: _HEADER.size + s.size + TAG_BYTES for k, s in _BODY.items()}


class OperatorError(MartedError):
    """The operator link cannot run (bad key file, address in use)."""


class KeyFileError(OperatorError, BadInput):
    def __init__(self, path: str, problem: str) -> None:
        self.path = path
        super().__init__(f"operator key {path}: {problem}")


class FrameRejected(Exception):
    """A datagram that is not an authentic, fresh frame; ``reason`` is a short category."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}" if detail else reason)


def state_code(name: str) -> int:
    return _STATE_CODES.get(name, OTHER_STATE)


def state_name(code: int) -> str:
    return STATES[code] if code < len(STATES) else "other"


@dataclass(frozen=True, slots=True)
class Telemetry:
    """Compact rover status: what the command center needs to watch a run."""

    mission_s: float
    state: str
    x_m: float
    y_m: float
    yaw_rad: float
    progress: float  # fraction of the run's goal done, 0..1
    loads: int  # loads dumped in the bin
    pose_valid: bool = True
    estopped: bool = False
    paused: bool = False
    recording: bool = False


@dataclass(frozen=True, slots=True)
class Frame:
    kind: Kind
    session: int
    counter: int
    command: Command | None = None
    acked_counter: int = 0
    outcome: Outcome | None = None
    state: str = ""
    telemetry: Telemetry | None = None
    nonce: int = 0  # HELLO
    echo_session: int = 0  # CHALLENGE: what it answers
    echo: int = 0
    reason: Reason | None = None


# ---------------------------------------------------------------------------------------------
# Keys
# ---------------------------------------------------------------------------------------------


def load_key(path: str | Path) -> bytes:
    """The shared key: hex (at least 32 bytes) on one line, in a file only its owner can read."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError as err:
        raise KeyFileError(str(p), f"cannot read: {err.strerror or err}") from err
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(str(p), "not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(str(p), f"mode {stat.S_IMODE(st.st_mode):04o} lets group or others in; "
                                   f"run chmod 600 {p}")
    try:
        text = p.read_text(encoding="ascii").strip()
        key = bytes.fromhex(text)
    except OSError as err:
        raise KeyFileError(str(p), f"cannot read: {err.strerror or err}") from err
    except (UnicodeDecodeError, ValueError) as err:
        raise KeyFileError(str(p), "expected the key as hex digits on one line") from err
    if len(key) < KEY_MIN_BYTES:
        raise KeyFileError(str(p), f"key has {len(key)} bytes, needs at least {KEY_MIN_BYTES}")
    return key


def write_new_key(path: str | Path) -> None:
    """Create a fresh random key file with mode 0600 (refuses to overwrite one)."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError as err:
        raise KeyFileError(str(p), "exists already; remove it first to make a new key") from err
    except OSError as err:
        raise KeyFileError(str(p), f"cannot create: {err.strerror or err}") from err
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(os.urandom(KEY_MIN_BYTES).hex() + "\n")


# ---------------------------------------------------------------------------------------------
# Sessions
# ---------------------------------------------------------------------------------------------


def new_nonce() -> int:
    """A client's HELLO nonce: 64 random bits, never 0."""
    return secrets.randbits(64) or 1


class Session:
    """One operator session: the highest counter accepted from the client and the rover's own."""

    __slots__ = ("id", "last_rx", "last_tx")

    def __init__(self, session_id: int) -> None:
        self.id = session_id
        self.last_rx = 0
        self.last_tx = 0

    def next_tx(self) -> int:
        """The rover's next counter in this session (ACK, TELEMETRY, CHALLENGE)."""
        self.last_tx = min(self.last_tx + 1, COUNTER_MAX)
        return self.last_tx


RequestKey = tuple[int, int]  # (0, HELLO nonce) or (session, counter) of a refused command


class SessionTable:
    """The sessions this rover opened since it started, held in memory only.

    A CHALLENGE opens a *pending* session; the first command accepted in it makes it *active*.
    The same request (a resent HELLO, a replayed command) is answered with the same pending
    session, so replays cannot churn the table; a flood of new HELLOs evicts only the oldest
    pending sessions, never an active one while pending ones remain.
    """

    def __init__(self, max_active: int = 8, max_pending: int = 16,
                 random_u32: Callable[[], int] = lambda: secrets.randbits(32)) -> None:
        self.max_active = max_active
        self.max_pending = max_pending
        self._random_u32 = random_u32
        self._active: collections.OrderedDict[int, Session] = collections.OrderedDict()
        self._pending: collections.OrderedDict[int, Session] = collections.OrderedDict()
        self._offers: collections.OrderedDict[RequestKey, int] = collections.OrderedDict()

    def __len__(self) -> int:
        return len(self._active) + len(self._pending)

    def get(self, session_id: int) -> Session | None:
        return self._active.get(session_id) or self._pending.get(session_id)

    def offer(self, request: RequestKey) -> Session:
        """The pending session answering ``request`` (the same one for the same request)."""
        known = self._offers.get(request)
        if known is not None and (session := self._pending.get(known)) is not None:
            return session
        while True:
            session_id = self._random_u32() & COUNTER_MAX
            if session_id != 0 and self.get(session_id) is None:
                break
        session = Session(session_id)
        self._pending[session_id] = session
        self._offers[request] = session_id
        while len(self._pending) > self.max_pending:
            self._pending.popitem(last=False)
        while len(self._offers) > self.max_pending:
            self._offers.popitem(last=False)
        return session

    def accept(self, session: Session, counter: int) -> None:
        """Record an accepted command: raises the session's high-water mark, makes it active."""
        session.last_rx = max(session.last_rx, counter)
        if self._pending.pop(session.id, None) is not None:
            self._active[session.id] = session
            while len(self._active) > self.max_active:
                self._active.popitem(last=False)
        else:
            self._active.move_to_end(session.id)


# ---------------------------------------------------------------------------------------------
# Encoding and decoding
# ---------------------------------------------------------------------------------------------


def _tag(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()[:TAG_BYTES]


def _seal(key: bytes, kind: Kind, session: int, counter: int, body: bytes) -> bytes:
    head = _HEADER.pack(MAGIC, VERSION, kind, session, counter) + body
    return head + _tag(key, head)


def encode_hello(key: bytes, nonce: int) -> bytes:
    return _seal(key, Kind.HELLO, 0, 0, _HELLO.pack(nonce))


def encode_challenge(key: bytes, session: int, counter: int, echo_session: int, echo: int,
                     reason: Reason) -> bytes:
    return _seal(key, Kind.CHALLENGE, session, counter, _CHALLENGE.pack(echo_session, echo, reason))


def encode_command(key: bytes, session: int, counter: int, command: Command) -> bytes:
    return _seal(key, Kind.COMMAND, session, counter, _COMMAND.pack(command))


def encode_ack(key: bytes, session: int, counter: int, acked_counter: int, outcome: Outcome,
               state: str) -> bytes:
    return _seal(key, Kind.ACK, session, counter, _ACK.pack(acked_counter, outcome, state_code(state)))


def _clamp_i16(v: float) -> int:
    if not math.isfinite(v):
        return 0
    return max(-32768, min(32767, round(v)))


def encode_telemetry(key: bytes, session: int, counter: int, t: Telemetry) -> bytes:
    finite_pose = all(math.isfinite(v) for v in (t.x_m, t.y_m, t.yaw_rad))
    flags = ((FLAG_POSE_VALID if t.pose_valid and finite_pose else 0) | (FLAG_ESTOPPED if t.estopped else 0)
             | (FLAG_PAUSED if t.paused else 0) | (FLAG_RECORDING if t.recording else 0))
    yaw_deg = math.degrees(math.remainder(t.yaw_rad, math.tau)) if math.isfinite(t.yaw_rad) else 0.0
    progress = t.progress if math.isfinite(t.progress) else 0.0
    mission_ms = t.mission_s * 1000.0 if math.isfinite(t.mission_s) else 0.0
    body = _TELEMETRY.pack(
        max(0, min(0xFFFFFFFF, round(mission_ms))), state_code(t.state), flags,
        _clamp_i16(t.x_m * 1000.0), _clamp_i16(t.y_m * 1000.0), _clamp_i16(yaw_deg * 100.0),
        max(0, min(1000, round(progress * 1000.0))), max(0, min(255, t.loads)),
    )
    return _seal(key, Kind.TELEMETRY, session, counter, body)


def _enum(cls: type[enum.IntEnum], code: int, what: str) -> enum.IntEnum:
    try:
        return cls(code)
    except ValueError:
        raise FrameRejected("garbage", f"unknown {what} {code}") from None


def decode(key: bytes, data: bytes) -> Frame:
    """Parse and authenticate one datagram; raises :class:`FrameRejected` (never anything else)."""
    if len(data) < _HEADER.size + TAG_BYTES:
        raise FrameRejected("truncated", f"{len(data)} bytes")
    magic, version, kind_code, session, counter = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise FrameRejected("garbage", "bad magic")
    if version != VERSION:
        raise FrameRejected("version", f"version {version}, expected {VERSION}")
    kind = Kind(_enum(Kind, kind_code, "kind"))
    expected = FRAME_BYTES[kind]
    if len(data) != expected:
        raise FrameRejected("truncated" if len(data) < expected else "garbage",
                            f"{kind.name.lower()} frame of {len(data)} bytes, expected {expected}")
    head, tag = data[:-TAG_BYTES], data[-TAG_BYTES:]
    # Constant-time comparison: the tag must not leak through timing.
    if not hmac.compare_digest(tag, _tag(key, head)):
        raise FrameRejected("bad_tag", "authentication failed (wrong key or altered frame)")
    body = head[_HEADER.size:]
    if kind is Kind.HELLO:
        if session != 0 or counter != 0:
            raise FrameRejected("garbage", "hello frame with a session or counter")
        (nonce,) = _HELLO.unpack(body)
        return Frame(kind, 0, 0, nonce=nonce)
    if session == 0 or counter == 0:
        raise FrameRejected("garbage", f"{kind.name.lower()} frame outside a session")
    if kind is Kind.CHALLENGE:
        echo_session, echo, reason_code = _CHALLENGE.unpack(body)
        reason = Reason(_enum(Reason, reason_code, "challenge reason"))
        return Frame(kind, session, counter, echo_session=echo_session, echo=echo, reason=reason)
    if kind is Kind.COMMAND:
        (code,) = _COMMAND.unpack(body)
        return Frame(kind, session, counter, command=Command(_enum(Command, code, "command")))
    if kind is Kind.ACK:
        acked, outcome_code, state = _ACK.unpack(body)
        outcome = Outcome(_enum(Outcome, outcome_code, "outcome"))
        return Frame(kind, session, counter, acked_counter=acked, outcome=outcome, state=state_name(state))
    ms, state, flags, x_mm, y_mm, yaw_cdeg, permille, loads = _TELEMETRY.unpack(body)
    tel = Telemetry(
        mission_s=ms / 1000.0, state=state_name(state), x_m=x_mm / 1000.0, y_m=y_mm / 1000.0,
        yaw_rad=math.radians(yaw_cdeg / 100.0), progress=permille / 1000.0, loads=loads,
        pose_valid=bool(flags & FLAG_POSE_VALID), estopped=bool(flags & FLAG_ESTOPPED),
        paused=bool(flags & FLAG_PAUSED), recording=bool(flags & FLAG_RECORDING),
    )
    return Frame(kind, session, counter, state=tel.state, telemetry=tel)
