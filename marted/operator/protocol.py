"""The operator link's wire format: pure framing, HMAC-SHA256 authentication, replay protection.

Every frame, in either direction, is one UDP datagram (big-endian)::

    magic "MT" | version u8 | kind u8 | counter u64 | body (fixed size per kind) | tag 16 B

* ``counter`` is the sender's wall-clock time in microseconds since the Unix epoch, strictly
  increasing per sender (a sender that would repeat or go back uses ``last + 1``). The receiver
  keeps the highest counter it accepted and refuses anything not above it (a replay), and
  refuses counters further than ``max_clock_skew_s`` from its own wall clock (a replay captured
  before a restart, when the high-water mark may be lost).
* ``tag`` is HMAC-SHA256 over everything before it, truncated to 128 bits (RFC 2104 section 5
  allows truncation to half the output; 16 bytes keeps forgery at 2^-128 per try). The kind
  byte is covered, so a telemetry frame cannot be replayed as a command.
* Bodies: COMMAND ``command u8``; ACK ``acked counter u64 | result u8 | state u8``; TELEMETRY
  ``mission ms u32 | state u8 | flags u8 | x mm i16 | y mm i16 | yaw centidegrees i16 |
  progress per mille u16 | loads u8`` (15 bytes: a whole telemetry frame is 43 bytes, 71 on
  the wire with the IPv4 and UDP headers).

Everything that does not parse and authenticate raises :class:`FrameRejected` with a
``reason`` the link counts and logs; nothing is ever half-accepted.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import math
import os
import stat
import struct
from dataclasses import dataclass
from pathlib import Path

from marted.errors import BadInput, MartedError

MAGIC = b"MT"
VERSION = 1
TAG_BYTES = 16
KEY_MIN_BYTES = 32
# IPv4 (20) + UDP (8): what every datagram costs on the wire besides its payload.
WIRE_OVERHEAD_BYTES = 28

_HEADER = struct.Struct(">2sBBQ")
_COMMAND = struct.Struct(">B")
_ACK = struct.Struct(">QBB")
_TELEMETRY = struct.Struct(">IBBhhhHB")


class Kind(enum.IntEnum):
    COMMAND = 1
    ACK = 2
    TELEMETRY = 3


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

_BODY = {Kind.COMMAND: _COMMAND, Kind.ACK: _ACK, Kind.TELEMETRY: _TELEMETRY}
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
    counter: int
    command: Command | None = None
    acked_counter: int = 0
    outcome: Outcome | None = None
    state: str = ""
    telemetry: Telemetry | None = None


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
# Counters
# ---------------------------------------------------------------------------------------------


class CounterSource:
    """Strictly increasing time-based counters (microseconds of wall time)."""

    def __init__(self, last: int = 0) -> None:
        self._last = last

    def next(self, wall_s: float) -> int:
        c = max(int(wall_s * 1e6), self._last + 1)
        self._last = c
        return c


class ReplayGuard:
    """Accepts each counter once, in increasing order and near the receiver's wall clock."""

    def __init__(self, max_skew_s: float, last: int = 0) -> None:
        self.max_skew_s = max_skew_s
        self.last = last

    def check(self, counter: int, wall_s: float) -> None:
        if counter <= self.last:
            raise FrameRejected("replayed", f"counter {counter} not above {self.last}")
        skew_s = counter * 1e-6 - wall_s
        if abs(skew_s) > self.max_skew_s:
            raise FrameRejected("stale", f"counter is {skew_s:+.1f} s from this clock (limit {self.max_skew_s:g} s)")

    def accept(self, counter: int) -> None:
        self.last = counter


# ---------------------------------------------------------------------------------------------
# Encoding and decoding
# ---------------------------------------------------------------------------------------------


def _tag(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()[:TAG_BYTES]


def _seal(key: bytes, kind: Kind, counter: int, body: bytes) -> bytes:
    head = _HEADER.pack(MAGIC, VERSION, kind, counter) + body
    return head + _tag(key, head)


def encode_command(key: bytes, counter: int, command: Command) -> bytes:
    return _seal(key, Kind.COMMAND, counter, _COMMAND.pack(command))


def encode_ack(key: bytes, counter: int, acked_counter: int, outcome: Outcome, state: str) -> bytes:
    return _seal(key, Kind.ACK, counter, _ACK.pack(acked_counter, outcome, state_code(state)))


def _clamp_i16(v: float) -> int:
    if not math.isfinite(v):
        return 0
    return max(-32768, min(32767, round(v)))


def encode_telemetry(key: bytes, counter: int, t: Telemetry) -> bytes:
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
    return _seal(key, Kind.TELEMETRY, counter, body)


def decode(key: bytes, data: bytes) -> Frame:
    """Parse and authenticate one datagram; raises :class:`FrameRejected` (never anything else)."""
    if len(data) < _HEADER.size + TAG_BYTES:
        raise FrameRejected("truncated", f"{len(data)} bytes")
    magic, version, kind_code, counter = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise FrameRejected("garbage", "bad magic")
    if version != VERSION:
        raise FrameRejected("version", f"version {version}, expected {VERSION}")
    try:
        kind = Kind(kind_code)
    except ValueError:
        raise FrameRejected("garbage", f"unknown kind {kind_code}") from None
    expected = FRAME_BYTES[kind]
    if len(data) != expected:
        raise FrameRejected("truncated" if len(data) < expected else "garbage",
                            f"{kind.name.lower()} frame of {len(data)} bytes, expected {expected}")
    head, tag = data[:-TAG_BYTES], data[-TAG_BYTES:]
    # Constant-time comparison: the tag must not leak through timing.
    if not hmac.compare_digest(tag, _tag(key, head)):
        raise FrameRejected("bad_tag", "authentication failed (wrong key or altered frame)")
    body = head[_HEADER.size:]
    if kind is Kind.COMMAND:
        (code,) = _COMMAND.unpack(body)
        try:
            command = Command(code)
        except ValueError:
            raise FrameRejected("garbage", f"unknown command {code}") from None
        return Frame(kind, counter, command=command)
    if kind is Kind.ACK:
        acked, outcome_code, state = _ACK.unpack(body)
        try:
            outcome = Outcome(outcome_code)
        except ValueError:
            raise FrameRejected("garbage", f"unknown outcome {outcome_code}") from None
        return Frame(kind, counter, acked_counter=acked, outcome=outcome, state=state_name(state))
    ms, state, flags, x_mm, y_mm, yaw_cdeg, permille, loads = _TELEMETRY.unpack(body)
    tel = Telemetry(
        mission_s=ms / 1000.0, state=state_name(state), x_m=x_mm / 1000.0, y_m=y_mm / 1000.0,
        yaw_rad=math.radians(yaw_cdeg / 100.0), progress=permille / 1000.0, loads=loads,
        pose_valid=bool(flags & FLAG_POSE_VALID), estopped=bool(flags & FLAG_ESTOPPED),
        paused=bool(flags & FLAG_PAUSED), recording=bool(flags & FLAG_RECORDING),
    )
    return Frame(kind, counter, state=tel.state, telemetry=tel)
