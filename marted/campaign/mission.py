"""One mission of a campaign: what goes to a worker, what comes back, and the worker's entry point.

Workers send back plain data only (strings, numbers, dicts): an exception object is turned into
a one-line reason in the worker, so the parent never has to rebuild one from a pickle.
"""

from __future__ import annotations

import hashlib
import json
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marted.config import Config

RESULT_FILE = "result.json"
# Virtual time standing still this long in wall time fails the mission (as ``marted sim`` does),
# so a hung mission is recorded with its reason even without a --timeout-s.
STALL_WALL_S = 60.0
# What a mission can end as: "done", "failed" (it raised), "timeout", "lost" (its worker died).
STATUSES = ("done", "failed", "timeout", "lost")


@dataclass(frozen=True)
class MissionSpec:
    """One mission of a campaign: its key, its config and where its outputs go."""

    key: str
    config: Config
    run_dir: Path
    params: dict[str, Any] = field(default_factory=dict)
    through_emulators: bool = False
    realtime: bool = False
    # This mission's own wall-time limit, instead of the engine's (a mission on the wall clock
    # needs more than one in virtual time); not part of what the mission is.
    timeout_s: float | None = None

    def fingerprint(self) -> str:
        """What the mission is: its whole config and how it runs (resume reruns a changed one)."""
        text = self.config.model_dump_json() + f"|{self.through_emulators}|{self.realtime}"
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def job(self, log_level: str) -> tuple[Config, str, str, bool, bool]:
        """The arguments of :func:`run_one` (what goes to the worker)."""
        return (self.config, str(self.run_dir), log_level, self.through_emulators, self.realtime)


@dataclass
class MissionResult:
    """What came back for one mission: plain data only."""

    key: str
    status: str  # one of STATUSES
    summary: dict[str, Any] | None
    error: str
    attempts: int
    params: dict[str, Any]
    worker_wall_s: float = 0.0

    def to_json(self) -> dict[str, Any]:
        return {"key": self.key, "status": self.status, "error": self.error, "attempts": self.attempts,
                "params": self.params, "worker_wall_s": self.worker_wall_s, "summary": self.summary}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> MissionResult:
        return cls(key=str(data["key"]), status=str(data["status"]), summary=data.get("summary"),
                   error=str(data.get("error", "")), attempts=int(data.get("attempts", 1)),
                   params=dict(data.get("params", {})), worker_wall_s=float(data.get("worker_wall_s", 0.0)))

    @classmethod
    def from_worker(cls, spec: MissionSpec, out: dict[str, Any], attempts: int) -> MissionResult:
        """The result of :func:`run_one`'s plain-data answer for ``spec``."""
        return cls(spec.key, out["status"], out["summary"], out["error"], attempts, spec.params,
                   out["worker_wall_s"])


def run_one(config: Config, run_dir: str, log_level: str = "warning", through_emulators: bool = False,
            realtime: bool = False) -> dict[str, Any]:
    """Run one mission and write its outputs: ``{"status", "summary", "error", "worker_wall_s"}``.

    Every exception is turned into a string here, in the worker: the parent never unpickles one.
    """
    from marted import clock, logsetup
    from marted.simrun import run_mission, write_outputs

    logsetup.configure(log_level, config.logging.format)  # type: ignore[arg-type]
    wall0 = time.perf_counter()
    try:
        # The CAN driver's reader thread needs a moment of real time to hand frames over.
        outcome = clock.run(run_mission(config, through_emulators=through_emulators), virtual=not realtime,
                            real_io_grace_s=0.0005 if through_emulators else 0.0,
                            stall_wall_s=None if realtime else STALL_WALL_S)
        write_outputs(outcome, Path(run_dir))
        summary: dict[str, Any] = json.loads(json.dumps(outcome.summary))
        return {"status": "done", "summary": summary, "error": "",
                "worker_wall_s": round(time.perf_counter() - wall0, 3)}
    except Exception as err:  # one mission's crash is recorded, never raised
        last = traceback.extract_tb(err.__traceback__)[-1:] if err.__traceback__ else []
        where = f" at {Path(last[0].filename).name}:{last[0].lineno}" if last else ""
        return {"status": "failed", "summary": None, "error": f"{type(err).__name__}: {err}{where}",
                "worker_wall_s": round(time.perf_counter() - wall0, 3)}
