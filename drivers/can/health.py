"""When the drive must stop, and the counters it reports: pure policy over fault names.

A fault name is ``command_stale``, ``<stream>_stale`` / ``<stream>_counter_stuck`` (odometry,
speed, status), ``bus:<condition>`` or ``controller:<fault>``; :func:`must_stop` says which hold
the wheels. Error frames are counted per kind and logged at most every 10 s a kind.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

log = logging.getLogger("marted.drivers.can.driver")

# Controller faults after which the driver holds the wheels; the others only inform.
HARD_CONTROLLER_FAULTS = frozenset(
    {"overcurrent_left", "overcurrent_right", "overtemperature", "undervoltage", "encoder_left",
     "encoder_right"}
)
ERROR_LOG_INTERVAL_S = 10.0
# python-can's slcan backend parses only frame lines: an adapter's status (the ``F`` reply) and
# its unsolicited state or error lines are dropped, and no error frame is ever made, so a bus-off
# there shows only as silence.
SILENT_WHEN_BUS_OFF = frozenset({"slcan"})


@dataclass(frozen=True, slots=True)
class DriveStats:
    frames_sent: int
    sends_failed: int
    frames_bad: int
    frames_lost: int
    frames_repeated: int  # received with the counter of the frame before: not fresh
    tx_overruns: int
    reopens: int
    error_frames: dict[str, int]  # error-frame conditions seen, by kind (decode_error_frame names)
    bus_offs: int
    bus_off_recoveries: int
    last_bus_off_s: float  # bus-off until the controller was heard again, last time (nan: never)
    silences: int  # a bus without error reports (slcan) silent while commanding
    silence_recoveries: int
    last_silence_s: float  # silence until the controller was heard again, last time (nan: never)


def must_stop(faults: tuple[str, ...]) -> bool:
    """Whether any of ``faults`` holds the wheels."""
    return any(
        f in ("command_stale", "controller:fault_state") or f.endswith(("_stale", "_counter_stuck"))
        or f.startswith("bus:") or f.removeprefix("controller:") in HARD_CONTROLLER_FAULTS
        for f in faults
    )


def log_transitions(before: tuple[str, ...], after: tuple[str, ...]) -> None:
    """Log each fault that starts (saying whether it holds the wheels) and each that ends."""
    for name in sorted(set(after) - set(before)):
        log.warning("drive fault: %s (wheels held)" if must_stop((name,)) else "drive fault: %s", name)
    for name in sorted(set(before) - set(after)):
        log.info("drive fault cleared: %s", name)


class ErrorFrameCounter:
    """Error-frame conditions seen, by kind; the first of a kind is logged, then a count every 10 s."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self._logged: dict[str, tuple[float, int]] = {}  # kind -> (logged at, count then)

    def count(self, name: str, now: float) -> None:
        count = self.counts.get(name, 0) + 1
        self.counts[name] = count
        logged = self._logged.get(name)
        if logged is None:
            log.warning("can bus: error frame %s", name)
            self._logged[name] = (now, count)
        elif now - logged[0] >= ERROR_LOG_INTERVAL_S:
            log.warning("can bus: error frame %s x%d in the last %.0f s (%d in all)", name, count - logged[1],
                        now - logged[0], count)
            self._logged[name] = (now, count)
