"""Fault injection at every mission state: no fault may kill the mission or keep the wheels turning.

Each case runs the daemon's own mission on the simulated rover and injects one fault (or two, the
second during the recovery from the first) the moment the mission first enters a given state:
the IMU detached, sending NaN or with its clock leaping ahead; the LIDAR disconnected, stalled or
sending frames that fail their checksums; the CAN bus silent, the controller stuck or the bus
off; no path; the rover shaken while the gyro is zeroed. Operator PAUSE/RESUME, E-STOP and ABORT
are pressed in every state too.

Every case must end in a defined state with a reason (nothing escapes the mission), with the
rover standing still within the deadman time (plus braking) whenever the daemon stopped for a
fault, and with zero commands on the wheels at the end. A case that recovered is ended by an
e-stop shortly after, which keeps the matrix to a few minutes.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import pytest

from marted import clock
from marted.config import Config, load
from marted.daemon import Daemon
from marted.planning.planner import PlanResult
from marted.sim.rig import SimRig
from marted.simrun import SimOutcome, run_mission

pytestmark = pytest.mark.slow

STATES = ("zero_gyro", "localize", "face_obstacles", "sweep", "plan", "drive", "dig", "face_start", "dump")
DEVICE_FAULTS = ("imu_detach", "imu_nan", "imu_time_jump", "lidar_disconnect", "lidar_stall", "lidar_garbage",
                 "can_silence", "can_stuck", "can_bus_off")
# Which daemon fault each injected kind must raise (None: the daemon absorbs it and goes on).
EXPECTED_FAULT = {"imu_detach": "imu", "imu_nan": "imu", "imu_time_jump": None, "lidar_disconnect": "lidar",
                  "lidar_stall": "lidar", "lidar_garbage": "lidar", "can_silence": "drive", "can_stuck": "drive",
                  "can_bus_off": "drive"}
FAULT_S = 3.0
# Detection (stale odometry 0.3 s, the idle LIDAR check 1 s + its 2 s stall bound) plus the
# controllers' 250 ms deadman and braking from 0.4 m/s at 3 m/s^2.
STILL_WITHIN_S = {"imu": 0.6, "drive": 0.9, "lidar": 3.6}
# How long a recovered case runs on before the e-stop that ends it.
RUN_ON_S = 3.0


def _config(**mission: float) -> Config:
    base = load("configs/sim.toml")
    return base.with_updates(sim={"seed": 2}, mission={"duration_s": 300.0, "dig_dwell_s": 4.0, "dump_dwell_s": 4.0,
                                                       **mission})


@dataclass
class Watch:
    """What the hook saw: injections, the rover's true motion, and the commands on the wheels."""

    injected: list[tuple[float, str]] = field(default_factory=list)
    motion: list[tuple[float, float]] = field(default_factory=list)  # (t, |v| + |omega| * half track)
    commands: list[tuple[float, float, float]] = field(default_factory=list)
    states: list[tuple[float, str]] = field(default_factory=list)  # every state change, on the daemon's clock
    on_enter: dict[str, Callable[[], None]] = field(default_factory=dict)  # run once as a state is entered
    ended_by_estop: bool = False
    operator: str = ""


def _log(d: Daemon, rig: SimRig, watch: Watch) -> None:
    """Log every state change of the daemon and every command reaching the controllers."""
    set_state = d.primitives.set_state

    def state(name: str, detail: str = "") -> None:
        watch.states.append((d.clock.now_s(), name))
        set_state(name, detail)
        action = watch.on_enter.pop(name, None)
        if action is not None:  # at the state's entry: a recovery may take only milliseconds now
            action()

    d.primitives.set_state = state  # type: ignore[method-assign]
    _log_commands(rig, watch)


def _log_commands(rig: SimRig, watch: Watch) -> None:
    apply = rig.command_drive

    def logged(t_s: float, left_m_s: float, right_m_s: float) -> None:
        watch.commands.append((t_s, left_m_s, right_m_s))
        apply(t_s, left_m_s, right_m_s)

    rig.command_drive = logged  # type: ignore[method-assign]


async def _enter(d: Daemon, state: str, watch: Watch, rig: SimRig) -> None:
    while d.state_name != state:
        await asyncio.sleep(0.005)
        _sample(d, rig, watch)


def _sample(d: Daemon, rig: SimRig, watch: Watch) -> None:
    s = rig.truth()
    watch.motion.append((d.clock.now_s(), abs(s.v_m_s) + abs(s.omega_rad_s) * 0.5 * d.config.rover.track_m))


def _inject(d: Daemon, rig: SimRig, kind: str, watch: Watch, length_s: float = FAULT_S) -> None:
    now = d.clock.now_s()
    watch.injected.append((now, kind))
    if kind == "no_path":
        plan = d.core.replanner.plan
        until = now + length_s

        def refuse(*args: object) -> PlanResult:
            if d.clock.now_s() < until:
                return PlanResult(False, 0, (), 0.0, 0, 0.0, 0, "goal enclosed (injected)")
            return plan(*args)  # type: ignore[arg-type]

        d.core.replanner.plan = refuse  # type: ignore[method-assign]
        return
    if kind == "lidar_stall":
        # Idle, the LIDAR is checked every second and a scan may take 2 s: a shorter stall that
        # no step needed can pass unseen, harmlessly.
        length_s = max(length_s, 5.0)
    rig.inject(kind, now, -1.0 if kind == "imu_time_jump" else length_s)


async def _run_on(d: Daemon, rig: SimRig, watch: Watch, seconds: float) -> None:
    end = d.clock.now_s() + seconds
    while d.clock.now_s() < end:
        await asyncio.sleep(0.01)
        _sample(d, rig, watch)


async def _recovered(d: Daemon, rig: SimRig, watch: Watch, expect_stop: bool = True,
                     timeout_s: float = 90.0) -> None:
    """Until the mission has been through safe_stop/recover and is past them again (or ended),
    sampling motion; without ``expect_stop`` only a few seconds."""
    end = d.clock.now_s() + (timeout_s if expect_stop else FAULT_S + 1.0)
    seen_stop = False
    while d.clock.now_s() < end:
        await asyncio.sleep(0.01)
        _sample(d, rig, watch)
        if d.state_name in ("safe_stop", "recover"):
            seen_stop = True
        elif seen_stop and d.state_name not in ("safe_stop", "recover"):
            return


def _case(state: str, kinds: tuple[str, ...], mission: dict[str, float] | None = None,
          length_s: float = FAULT_S) -> tuple[SimOutcome, Watch]:
    watch = Watch()

    async def hook(d: Daemon, rig: SimRig) -> None:
        _log(d, rig, watch)
        await _enter(d, state, watch, rig)
        _inject(d, rig, kinds[0], watch, length_s)
        if len(kinds) > 1:
            # The second fault while the mission recovers from the first: injected as the
            # recovery starts (a rover already at rest relocalizes in one scan period).
            watch.on_enter["recover"] = lambda: _inject(d, rig, kinds[1], watch)
            while "recover" in watch.on_enter:
                await asyncio.sleep(0.005)
                _sample(d, rig, watch)
        await _recovered(d, rig, watch, expect_stop=any(EXPECTED_FAULT.get(k, "x") is not None for k in kinds))
        await _run_on(d, rig, watch, RUN_ON_S)
        watch.ended_by_estop = True
        d.estop()
        await _run_on(d, rig, watch, 60.0)

    out = clock.run(run_mission(_config(**(mission or {})), hook=hook), virtual=True)
    return out, watch


def _check_common(out: SimOutcome, watch: Watch) -> None:
    m = out.mission
    # Nothing escaped, and the end has a reason.
    assert not m.failed, m.ended
    assert m.ended, "no reason for the end"
    assert m.states[-1][1] == "done"
    assert m.states[-2][1] in ("aborted", "done") or m.ended.startswith("time budget"), m.states[-3:]
    # The wheels were told to stop at the end.
    assert watch.commands and watch.commands[-1][1:] == (0.0, 0.0), watch.commands[-3:]
    assert out.summary["collisions"] == 0, out.summary["collision_events"]


def _still_within(watch: Watch, t0: float, within_s: float) -> float:
    """When after ``t0`` the rover first stood still (motion below 1 cm/s), within ``within_s``."""
    for t, v in watch.motion:
        if t >= t0 and v < 0.01:
            return t - t0
        if t > t0 + within_s:
            break
    return math.inf


def _check_fault(out: SimOutcome, watch: Watch, kind: str) -> None:
    expected = EXPECTED_FAULT.get(kind)
    t_inj = next(t for t, k in watch.injected if k == kind)
    seen = [(t, name) for t, name, _ in out.daemon.metrics.faults_seen if t >= t_inj - 1e-9]
    if expected is None:
        return
    assert any(name == expected for _, name in seen), (kind, seen)
    t_fault = next(t for t, name in seen if name == expected)
    # A safe stop with the fault's reason, and the rover still within the deadman time.
    assert any(expected in reason for _, reason in out.mission.safe_stops) or "aborted" in out.mission.ended, \
        out.mission.safe_stops
    assert _still_within(watch, t_fault, STILL_WITHIN_S[expected]) <= STILL_WITHIN_S[expected], (kind, t_fault)
    assert t_fault - t_inj <= STILL_WITHIN_S[expected] + 0.5, (kind, t_fault - t_inj)


@pytest.mark.parametrize("state", STATES)
@pytest.mark.parametrize("kind", DEVICE_FAULTS)
def test_device_fault_in_every_state(kind: str, state: str) -> None:
    out, watch = _case(state, (kind,))
    _check_common(out, watch)
    _check_fault(out, watch, kind)
    if EXPECTED_FAULT[kind] is not None and not out.mission.ended.startswith("aborted: fault did not"):
        # Recovered: the mission went on after the fault, and only the e-stop ended it.
        assert out.mission.recoveries >= 1, out.mission.ended
    if kind == "imu_time_jump":
        # Absorbed (the AHRS clamps the one long step): no fault, only the e-stop (or the time
        # budget, for a jump in the last state) ended the run.
        assert out.mission.ended in ("aborted: emergency stop", "time budget used")
        assert out.mission.recoveries == 0


PAIRS = [(a, b) for a, b in zip(DEVICE_FAULTS, DEVICE_FAULTS[1:] + DEVICE_FAULTS[:1], strict=True)
         if EXPECTED_FAULT[a] is not None and EXPECTED_FAULT[b] is not None]


@pytest.mark.parametrize(("first", "second"), PAIRS)
@pytest.mark.parametrize("state", ["drive", "sweep"])
def test_a_second_fault_during_recovery(first: str, second: str, state: str) -> None:
    out, watch = _case(state, (first, second))
    _check_common(out, watch)
    _check_fault(out, watch, first)
    _check_fault(out, watch, second)
    assert out.mission.recoveries >= 1


def test_motion_while_zeroing_is_waited_out() -> None:
    watch = Watch()
    localized: list[float] = []

    async def hook(d: Daemon, rig: SimRig) -> None:
        _log_commands(rig, watch)
        _inject(d, rig, "imu_motion", watch)
        await _enter(d, "localize", watch, rig)
        localized.append(d.clock.now_s())

    out = clock.run(run_mission(_config(), hook=hook), virtual=True)
    _check_common(out, watch)
    # Zeroing waited for the shaking to end, then zeroed and the mission went on.
    assert localized and localized[0] > watch.injected[0][0] + FAULT_S
    assert out.daemon.core.calibration is not None and out.mission.cycles >= 1


def test_motion_that_never_stops_ends_the_mission_with_the_reason() -> None:
    watch = Watch()

    async def hook(d: Daemon, rig: SimRig) -> None:
        _log_commands(rig, watch)
        rig.inject("imu_motion", 0.0, -1.0)

    out = clock.run(run_mission(_config(zeroing_attempts=3, zeroing_retry_s=1.0), hook=hook), virtual=True)
    _check_common(out, watch)
    assert out.mission.ended.startswith("aborted: rover is not still"), out.mission.ended
    assert out.mission.ended.endswith("(tried 3 times)"), out.mission.ended
    assert "deg/s" in out.mission.ended


def test_motion_during_the_re_zero_after_an_imu_fault() -> None:
    out, watch = _case("drive", ("imu_detach", "imu_motion"))
    _check_common(out, watch)
    _check_fault(out, watch, "imu_detach")
    assert out.mission.recoveries >= 1


def test_motion_during_a_recalibration_stop_is_not_a_fault() -> None:
    out, watch = _case("recalibrate", ("imu_motion",), {"recalibrate_tilt_sigma_deg": 0.001})
    _check_common(out, watch)
    assert "recalibration" not in out.mission.ended


def test_no_path_is_a_safe_stop_with_the_reason_and_the_mission_goes_on() -> None:
    # Injected as a sweep starts: the plan after the sweep finds no path for a while.
    out, watch = _case("sweep", ("no_path",), length_s=10.0)
    _check_common(out, watch)
    assert any("no path" in reason and "injected" in reason for _, reason in out.mission.safe_stops)


OPERATOR_STATES = (*STATES, "recalibrate")


def _operator_case(state: str, command: str) -> tuple[SimOutcome, Watch, dict[str, float]]:
    watch = Watch(operator=command)
    times: dict[str, float] = {}

    async def hook(d: Daemon, rig: SimRig) -> None:
        _log(d, rig, watch)
        await _enter(d, state, watch, rig)
        times["pressed"] = d.clock.now_s()
        if command == "estop":
            d.estop()
        elif command == "abort":
            d.request_abort()
        else:
            d.pause()
        if command == "pause":
            await _run_on(d, rig, watch, 3.0)
            times["still"] = _still_within(watch, times["pressed"], 3.0)
            d.resume()
            await _recovered(d, rig, watch)
            await _run_on(d, rig, watch, RUN_ON_S)
            d.estop()
        await _run_on(d, rig, watch, 60.0)

    mission = {"recalibrate_tilt_sigma_deg": 0.001} if state == "recalibrate" else {}
    out = clock.run(run_mission(_config(**mission), hook=hook), virtual=True)
    return out, watch, times


@pytest.mark.parametrize("state", OPERATOR_STATES)
@pytest.mark.parametrize("command", ["estop", "abort", "pause"])
def test_operator_command_in_every_state(command: str, state: str) -> None:
    out, watch, times = _operator_case(state, command)
    _check_common(out, watch)
    # The state left the one pressed in (drive and turns included) within 0.1 s.
    left = next(t for t, name in watch.states if t >= times["pressed"] and name != state)
    assert left - times["pressed"] <= 0.1, (state, left - times["pressed"])
    if command == "estop":
        assert out.mission.ended == "aborted: emergency stop"
    elif command == "abort":
        assert out.mission.ended == "aborted: aborted by operator"
    else:
        assert times["still"] <= 0.6, times
        # Resumed: the mission went on from where the rover was, and the e-stop (or the time
        # budget, for a pause in the last state) ended it.
        assert out.mission.recoveries >= 1
        assert out.mission.ended in ("aborted: emergency stop", "time budget used")
    # After e-stop or abort nothing turned the wheels again.
    after = [c for c in watch.commands if c[0] >= times["pressed"] + 0.1]
    if command != "pause":
        assert all(c[1:] == (0.0, 0.0) for c in after), after[:3]
