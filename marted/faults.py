"""Faults and operator stops: the one place that says whether the rover may move now.

A fault is a named reason (``imu``, ``lidar``, ``drive``, ``task_<name>``...) set by whoever
sees it and cleared when it goes away; the operator's pause, abort and e-stop are flags beside
them. The drive task sends zero whenever :meth:`FaultBoard.blocked`; mission primitives call
:meth:`FaultBoard.check`, which raises :class:`MissionFault` so the mission's supervisor can
stop safely, recover and go on. :attr:`FaultBoard.interrupted` wakes every wait at once.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable

import structlog

log = structlog.get_logger(__name__)


class MissionFault(Exception):
    """Raised inside mission primitives when a fault or an operator stop interrupts them."""

    def __init__(self, reasons: dict[str, str]) -> None:
        self.reasons = dict(reasons)
        super().__init__("; ".join(f"{k}: {v}" for k, v in sorted(reasons.items())) or "stopped")

    def __reduce__(self) -> tuple[type[MissionFault], tuple[dict[str, str]]]:
        # Pickle rebuilds an exception from its args (the message); this one is built from reasons.
        return (type(self), (self.reasons,))


class MissionAborted(Exception):
    """The mission cannot go on (e-stop, abort, or a fault that never cleared)."""


class FaultBoard:
    """Active faults and operator flags; ``on_change(detail)`` hears every set and clear."""

    def __init__(self, now_s: Callable[[], float], on_change: Callable[[str], None]) -> None:
        self._now_s = now_s
        self._on_change = on_change
        self.faults: dict[str, str] = {}
        self.seen: list[tuple[float, str, str]] = []  # (t_s, name, reason) of each new fault
        self.paused = False
        self.estopped = False
        self.abort_requested = False
        # Set whenever the mission's current step must end now: waits wake on it.
        self.interrupted = asyncio.Event()

    def set(self, name: str, reason: str) -> None:
        if self.faults.get(name) != reason:
            new = name not in self.faults
            self.faults[name] = reason
            if new:
                self.seen.append((self._now_s(), name, reason))
                log.warning("fault", fault=name, reason=reason)
                self._on_change(f"fault {name}: {reason}")
        self.interrupted.set()

    def clear(self, name: str) -> None:
        if name in self.faults:
            reason = self.faults.pop(name)
            log.info("fault_cleared", fault=name, was=reason)
            self._on_change(f"fault {name} cleared")

    @property
    def blocked(self) -> bool:
        """The wheels must stand still: a fault, a pause or an e-stop."""
        return bool(self.faults) or self.paused or self.estopped

    def reasons(self) -> dict[str, str]:
        reasons = dict(self.faults)
        if self.estopped:
            reasons["estop"] = "emergency stop"
        if self.paused:
            reasons["paused"] = "paused by operator"
        return reasons

    def check(self) -> None:
        """Raise :class:`MissionFault` if the mission must not go on now."""
        reasons = self.reasons()
        if reasons:
            raise MissionFault(reasons)
