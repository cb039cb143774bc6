"""The RMC mission state machine: zero, localize, then dig-and-dump cycles while time allows.

zero the gyro -> initial fix (start-zone symmetry breaking, thesis 3.2) -> face the obstacle
area -> travel to a dig point (:mod:`marted.travel`) -> dig -> travel back -> dump at the bin ->
again while the 10-minute budget leaves time for another cycle. A fault interrupts the current
primitive with :class:`~marted.faults.MissionFault` (the wheels are already stopped): the mission
waits in ``safe_stop`` until it clears, recovers (zeroes the gyro after an IMU fault,
relocalizes) and runs the step again from where the rover is. An e-stop is final. One rule
supervises it all (:meth:`Mission.run`): whatever is raised ends in a defined state with the
wheels stopped and the reason (``aborted``, ``failed``, ``interrupted``); nothing escapes.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

import structlog

from marted.attitude.zeroing import ZeroingError
from marted.config import Config
from marted.faults import MissionAborted, MissionFault
from marted.primitives import Primitives
from marted.travel import Travel, turn_clearance_m

log = structlog.get_logger(__name__)


@dataclass
class MissionResult:
    cycles: int = 0
    regolith_kg: float = 0.0
    mission_s: float = 0.0
    ended: str = ""
    states: list[tuple[float, str]] = field(default_factory=list)
    safe_stops: list[tuple[float, str]] = field(default_factory=list)
    recoveries: int = 0
    # Each cycle done: (start_s, end_s, route_m), times from the mission's start.
    cycle_log: list[tuple[float, float, float]] = field(default_factory=list)
    # An error the mission did not expect ended it (a defect): the service exits non-zero.
    failed: bool = False


def dig_candidates(cfg: Config) -> list[tuple[float, float]]:
    """Where to dig, best first: the middle of the mining area, then a ring of points around it.

    All keep a turn-in-place clearance from the walls; the others serve when obstacles (true
    or falsely detected) close the way to the first (goal enclosed or blocked).
    """
    a = cfg.arena
    turn_r = turn_clearance_m(cfg)
    x_mid = a.obstacle_zone_end_m + 0.5 * (a.length_m - a.obstacle_zone_end_m)
    y_mid = 0.5 * a.width_m
    dx = min(0.6, 0.5 * (a.length_m - a.obstacle_zone_end_m) - turn_r)
    dy = min(0.7, 0.5 * a.width_m - turn_r)
    points = [(x_mid, y_mid)]
    if dx > 0.0 and dy > 0.0:
        for ox, oy in ((-dx, 0.0), (0.0, -dy), (0.0, dy), (-dx, -dy), (-dx, dy), (dx, 0.0), (dx, -dy), (dx, dy)):
            points.append((x_mid + ox, y_mid + oy))
    return points


def dump_candidates(cfg: Config) -> list[tuple[float, float]]:
    """Where to dump (facing the bin at the starting-end wall, yaw pi), best first.

    The rover's back end stays clear of the wall by the turn clearance; off-centre points keep
    the rover's whole width in front of the bin.
    """
    a, r = cfg.arena, cfg.rover
    turn_r = turn_clearance_m(cfg)
    lo = max(a.bin.y_min_m + 0.5 * r.width_m, turn_r)
    hi = min(a.bin.y_max_m - 0.5 * r.width_m, a.width_m - turn_r)
    mid = min(max(0.5 * (a.bin.y_min_m + a.bin.y_max_m), lo), hi) if hi >= lo else 0.5 * a.width_m
    points = [(turn_r, mid)]
    if hi > lo:
        points += [(turn_r, lo + 0.25 * (hi - lo)), (turn_r, lo + 0.75 * (hi - lo))]
    return points


class Mission:
    def __init__(self, rover: Primitives) -> None:
        self.d = rover
        self.cfg = rover.config
        self.mc = rover.config.mission
        self.travel = Travel(self)
        self.result = MissionResult()
        self.t0_s = 0.0
        self.aborted = False
        self.dig_points = dig_candidates(self.cfg)
        self.dump_points = dump_candidates(self.cfg)
        self.dump_yaw_rad = math.pi

    def state(self, name: str, detail: str = "") -> None:
        self.result.states.append((self.d.clock.now_s() - self.t0_s, name))
        self.d.set_state(name, detail)

    def elapsed_s(self) -> float:
        return self.d.clock.now_s() - self.t0_s

    def remaining_s(self) -> float:
        return self.cfg.mission.duration_s - self.elapsed_s()

    async def run(self) -> MissionResult:
        self.t0_s = self.d.clock.now_s()
        try:
            # The duration is a hard limit, also for the first cycle (which starts whatever its
            # length): at the deadline the current step is cancelled and the rover stops.
            async with asyncio.timeout(self.cfg.mission.duration_s):
                await self._cycles()
        except TimeoutError:
            state = self.d.state_name
            self._end(f"time budget used: stopped at {self.elapsed_s():.0f} s during {state}, "
                      f"{self.result.cycles} cycle(s) done", "stopped", f"time budget used during {state}")
            log.warning("mission_stopped_at_duration", duration_s=self.cfg.mission.duration_s, state=state,
                        cycles=self.result.cycles)
        except MissionAborted as err:
            self._end(f"aborted: {err}", "aborted", str(err))
        except asyncio.CancelledError:
            # The service stops the mission (SIGTERM, Ctrl-C): say so, then let the stop go on.
            self._end("interrupted", "interrupted", "stopped by the service")
            raise
        except Exception as err:  # the supervisor's rule: nothing escapes, every end has a reason
            log.error("mission_failed", error=f"{type(err).__name__}: {err}", state=self.d.state_name)
            self.result.failed = True
            self._end(f"failed: {type(err).__name__}: {err}", "failed", f"{type(err).__name__}: {err}")
        finally:
            self.d.halt()
        self.result.mission_s = self.elapsed_s()
        self.state("done", self.result.ended)
        return self.result

    async def _cycles(self) -> None:
        """The start, then dig-and-dump cycles while the remaining time holds another one."""
        await self._guarded(self._start)
        cycle_s = None
        while True:
            c0, route0_m = self.elapsed_s(), self.d.driven_m
            needed = (cycle_s if cycle_s is not None else 0.0) + self.cfg.mission.return_reserve_s
            if self.result.cycles > 0 and self.remaining_s() < needed:
                self.result.ended = f"time budget: {self.remaining_s():.0f} s left, a cycle takes {cycle_s:.0f} s"
                break
            await self._guarded(self._to_mining)
            self.state("dig", f"{self.cfg.mission.dig_dwell_s:.0f} s")
            await self._guarded(lambda: self.d.wait(self.cfg.mission.dig_dwell_s))
            await self._guarded(self._to_bin)
            self.state("dump", f"{self.cfg.mission.dump_dwell_s:.0f} s")
            await self._guarded(lambda: self.d.wait(self.cfg.mission.dump_dwell_s))
            self.result.cycles += 1
            self.result.regolith_kg += self.cfg.rover.load_kg
            cycle_s = self.elapsed_s() - c0
            self.result.cycle_log.append((c0, self.elapsed_s(), self.d.driven_m - route0_m))
            log.info("cycle_done", cycles=self.result.cycles, cycle_s=round(cycle_s, 1),
                     elapsed_s=round(self.elapsed_s(), 1))
            if self.remaining_s() <= 0:
                self.result.ended = "time budget used"
                break

    def _end(self, ended: str, state: str, detail: str) -> None:
        self.d.halt()
        self.result.ended = ended
        self.result.mission_s = self.elapsed_s()
        self.state(state, detail)

    def _final(self, fault: BaseException | None = None) -> None:
        """Raise :class:`MissionAborted` when the operator ended the run."""
        if self.d.estopped:
            raise MissionAborted("emergency stop") from fault
        if self.aborted or self.d.abort_requested:
            raise MissionAborted("aborted by operator") from fault

    async def _guarded(self, step: Callable[[], Awaitable[None]]) -> None:
        """Run a mission step; on a fault, stop safely, recover, and run it again from where the
        rover is. Faults during the recovery are safe stops too; only the operator, a fault that
        never clears, or ``MAX_RECOVERIES_IN_A_ROW`` end the mission."""
        in_a_row = 0
        while True:
            try:
                await step()
                return
            except MissionFault as fault:
                self._final(fault)
                needs_zero = any(k.startswith("imu") for k in fault.reasons)
                while True:
                    in_a_row += 1
                    if in_a_row > self.mc.max_recoveries_in_a_row:
                        raise MissionAborted(f"{in_a_row - 1} faults in a row, last: {fault}") from fault
                    try:
                        await self._safe_stop(fault, needs_zero)
                        break
                    except MissionFault as again:
                        self._final(again)
                        fault = again
                        needs_zero = needs_zero or any(k.startswith("imu") for k in again.reasons)

    async def _safe_stop(self, fault: MissionFault, needs_zero: bool) -> None:
        """Wait with the wheels stopped until the fault clears (and the operator resumes), then
        recover; :class:`MissionFault` from the recovery goes back to :meth:`_guarded`."""
        self.state("safe_stop", str(fault))
        self.result.safe_stops.append((self.elapsed_s(), str(fault)))
        self.d.halt()
        t_end = self.d.clock.now_s() + self.mc.fault_recovery_timeout_s
        while True:
            await self.d.wait(0.25, check=False)
            self._final(fault)
            if not self.d.faults and not self.d.paused:
                break
            if self.d.clock.now_s() > t_end and self.d.faults:
                raise MissionAborted(f"fault did not clear in {self.mc.fault_recovery_timeout_s:.0f} s: {fault}")
        self.result.recoveries += 1
        self.state("recover", "fault cleared")
        # A detached IMU lost its integration: zero it again before trusting the attitude.
        if needs_zero:
            await self._zero()
        if self.d.tracking:
            await self.relocalize()

    async def _zero(self) -> None:
        """Zero the gyro; a rover that never keeps still for it ends the mission with the reason."""
        try:
            await self.d.zero_gyro()
        except ZeroingError as err:
            raise MissionAborted(str(err)) from err

    # ------------------------------------------------------------------ steps
    async def _start(self) -> None:
        self.state("zero_gyro")
        await self._zero()
        self.state("localize", "initial (start zone)")
        for attempt in range(self.mc.max_fix_attempts):
            fix = await self.d.localize(initial=True)
            if fix.ok:
                break
            # Look again: dust or a passing glitch spoils single scans, not the next one.
            await self.d.wait(0.5)
            log.warning("initial_fix_retry", attempt=attempt + 1, reason=fix.reason)
        else:
            raise MissionAborted("no initial localization")

    async def relocalize(self, *, fresh_ok: bool = False) -> None:
        """A fix standing still; with ``fresh_ok`` none when a fix on the move is recent enough
        (``mission.fix_max_age_s``)."""
        if fresh_ok and self.d.fix_age_s <= self.mc.fix_max_age_s:
            return
        fix = await self.d.localize(initial=False)
        if not fix.ok:
            log.warning("relocalize_failed", reason=fix.reason)

    async def _turn_clear(self, yaw_rad: float) -> None:
        """Turn in place to ``yaw_rad``, first backing straight off (:meth:`Travel.back_up`)
        when the footprint the turn sweeps from the fixed pose is not clear: a dump reached
        with the track drifted a few centimetres stands too near the wall to turn."""
        pose = self.d.pose()
        if not self.d.can_rotate(pose.x_m, pose.y_m, pose.yaw_rad, yaw_rad):
            await self.travel.back_up([])
        await self.d.turn_to(yaw_rad)

    async def _to_mining(self) -> None:
        self.state("face_obstacles")
        await self._turn_clear(0.0)
        await self.relocalize()
        reached = await self.travel.travel(self.dig_points, 0.0, sweep_ahead=True)
        self._prefer(self.dig_points, reached)

    async def _to_bin(self) -> None:
        self.state("face_start")
        await self._turn_clear(math.pi)
        await self.relocalize()
        reached = await self.travel.travel(self.dump_points, self.dump_yaw_rad, sweep_ahead=True)
        self._prefer(self.dump_points, reached)

    @staticmethod
    def _prefer(points: list[tuple[float, float]], reached: tuple[float, float]) -> None:
        """Try the goal reached last time first next time: its way is known."""
        points.remove(reached)
        points.insert(0, reached)
