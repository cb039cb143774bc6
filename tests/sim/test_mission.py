"""Whole missions: the daemon's own code on the simulated rover, in virtual time.

Each mission is scored against the simulator's ground truth (collisions, fix errors). Seeds
and durations are chosen to keep this file near a minute; ``marted sim --runs 200`` is the
campaign.
"""

from __future__ import annotations

import asyncio
import math

import pytest

from marted import clock
from marted.config import Box, Config, load
from marted.daemon import Daemon
from marted.mission import dig_candidates, dump_candidates
from marted.sim.rig import SimRig
from marted.simrun import SimOutcome, run_mission


def _config(seed: int, **updates: dict[str, object]) -> Config:
    base = load("configs/sim.toml")
    sim = {"seed": seed, **updates.pop("sim", {})}
    return base.with_updates(sim=sim, **updates)


def _run(config: Config, hook=None) -> SimOutcome:  # type: ignore[no-untyped-def]
    return clock.run(run_mission(config, hook=hook), virtual=True)


@pytest.mark.parametrize("seed", [2, 5])
def test_full_mission_digs_and_dumps_without_collision(seed: int) -> None:
    out = _run(_config(seed))
    s = out.summary
    assert s["collisions"] == 0, s["collision_events"]
    assert s["cycles"] >= 1
    assert s["success"] is True
    assert s["mission_s"] <= 600.0
    # Every fix against ground truth, and the tracked pose at each fix.
    assert s["max_localization_error_m"] < 0.025
    assert s["max_tracking_error_m"] < 0.20
    assert s["fixes_rejected"] <= 0.1 * s["fixes"]
    assert s["sim_s"] == pytest.approx(s["mission_s"], abs=1.0)
    assert s["imu_samples"] >= 0.95 * s["sim_s"] / 0.016
    # On the move: most fixes from scans taken while driving (deskewed, against ground truth at
    # their stamps), the track between fixes, and cycles after the first crossing that do not
    # stop to sweep the mapped field.
    assert s["moving_fixes"] >= 0.8 * s["fixes"]
    assert s["p99_moving_fix_error_m"] <= 0.010
    assert s["p99_tracking_error_m"] <= 0.050
    assert s["cycles"] >= 5 and s["efficiency"] >= 0.8
    later = [(t0, t1) for t0, t1, _ in out.mission.cycle_log[2:]]
    assert later and not any(name == "sweep" and any(t0 <= t < t1 for t0, t1 in later)
                             for t, name in out.mission.states)
    fc = s["first_crossing_map"]
    assert fc is not None and fc["obstacles"] == 5 and fc["missed"] == 0


def _reasons(out: SimOutcome) -> str:
    return " | ".join(r for _, r in out.mission.safe_stops)


def test_imu_detach_stops_safely_and_recovers() -> None:
    out = _run(_config(3, mission={"duration_s": 200.0},
                       sim={"faults": {"imu_detach_at_s": 40.0, "imu_reattach_after_s": 4.0}}))
    assert "imu" in _reasons(out)
    assert out.mission.recoveries >= 1
    assert out.summary["collisions"] == 0
    assert out.mission.cycles >= 1
    # The rover stood still while the IMU was away.
    assert any(name == "imu" for _, name, _ in out.daemon.metrics.faults_seen)


def test_lidar_disconnect_stops_safely_and_recovers() -> None:
    out = _run(_config(4, mission={"duration_s": 200.0},
                       sim={"faults": {"lidar_disconnect_at_s": 8.0, "lidar_reconnect_after_s": 3.0}}))
    assert "lidar" in _reasons(out)
    assert out.mission.recoveries >= 1
    assert out.summary["collisions"] == 0
    assert out.mission.cycles >= 1


def test_can_silence_stops_the_wheels_and_recovers() -> None:
    samples: list[tuple[float, float]] = []

    async def watch(d: Daemon, rig: SimRig) -> None:
        while True:
            await asyncio.sleep(0.05)
            samples.append((d.clock.now_s(), abs(rig.truth().v_m_s) + abs(rig.truth().omega_rad_s)))

    out = _run(_config(6, mission={"duration_s": 200.0},
                       sim={"faults": {"can_silence_at_s": 30.0, "can_silence_for_s": 3.0}}), watch)
    assert "drive" in _reasons(out)
    assert out.mission.recoveries >= 1
    assert out.summary["collisions"] == 0
    # Wheels at rest from 0.5 s into the silence until it ends (deadman plus braking).
    during = [m for t, m in samples if 30.5 <= t <= 33.0]
    assert during and max(during) < 1e-6


def test_no_path_is_a_safe_stop_with_the_reason() -> None:
    # An unmapped barrier across the whole obstacle area: the sweeps see it, no tier gets past.
    wall = Box(x_min_m=2.6, x_max_m=2.75, y_min_m=0.0, y_max_m=3.78, height_m=0.3)
    out = _run(_config(1, mission={"duration_s": 200.0}, sim={"unmapped_boxes": (wall.model_dump(),)}))
    assert out.summary["collisions"] == 0
    assert out.mission.cycles == 0
    assert out.mission.ended.startswith("aborted: no path")
    assert "no path" in _reasons(out)


def test_goal_candidates_stay_clear_of_the_walls_and_in_their_zones() -> None:
    cfg = _config(0)
    digs, dumps = dig_candidates(cfg), dump_candidates(cfg)
    a, r = cfg.arena, cfg.rover
    clear = 0.5 * math.hypot(r.length_m, r.width_m)
    assert len(digs) >= 5 and len(dumps) >= 2
    assert len(set(digs)) == len(digs) and len(set(dumps)) == len(dumps)
    for x, y in digs:
        assert a.obstacle_zone_end_m < x < a.length_m - clear
        assert clear < y < a.width_m - clear
    for x, y in dumps:
        assert clear < x < a.start_zone_end_m - clear
        # Facing the bin: the whole width of the rover in front of it.
        assert a.bin.y_min_m + 0.5 * r.width_m - 1e-9 <= y <= a.bin.y_max_m - 0.5 * r.width_m + 1e-9
    assert digs[0] == pytest.approx((0.5 * (a.obstacle_zone_end_m + a.length_m), 0.5 * a.width_m))


def test_estop_stops_the_drive_within_one_drive_period() -> None:
    seen: dict[str, float] = {}
    commands: list[tuple[float, float, float]] = []

    async def press(d: Daemon, rig: SimRig) -> None:
        # Every command that reaches the simulated controllers, from now on.
        apply = rig.command_drive

        def logged(t_s: float, left_m_s: float, right_m_s: float) -> None:
            commands.append((t_s, left_m_s, right_m_s))
            apply(t_s, left_m_s, right_m_s)

        rig.command_drive = logged  # type: ignore[method-assign]
        # Wait until the rover is driving, then press e-stop.
        while abs(rig.truth().v_m_s) < 0.2:  # noqa: ASYNC110 (polling the simulated body)
            await asyncio.sleep(0.01)
        seen["t"] = d.clock.now_s()
        d.estop()

    out = _run(_config(2, mission={"duration_s": 120.0}), press)
    assert "t" in seen
    after = [c for c in commands if c[0] >= seen["t"]]
    assert after, "no command reached the controllers after the e-stop"
    period_s = 0.001 * _config(2).tasks.drive_period_ms
    assert after[0][0] - seen["t"] <= period_s and after[0][1:] == (0.0, 0.0)
    assert all(c[1:] == (0.0, 0.0) for c in after)
    assert out.mission.ended == "aborted: emergency stop"
    # The mission left drive at once: its next state is the abort, within 0.1 s.
    t0 = out.daemon.clock.now_s() - out.summary["sim_s"]
    states_after = [(t, name) for t, name in out.mission.states if t0 + t >= seen["t"] - 1e-9]
    assert states_after[0][1] == "aborted" and t0 + states_after[0][0] - seen["t"] <= 0.1
    assert math.isfinite(out.summary["mission_s"])


def test_mission_through_the_real_drivers_and_emulators() -> None:
    """SCIP 2.0 over loopback TCP and DBC frames on a python-can bus, same mission code."""
    config = _config(2, mission={"duration_s": 60.0})
    out = clock.run(run_mission(config, through_emulators=True), virtual=True, real_io_grace_s=0.0005)
    assert type(out.daemon.devices.lidar).__name__ == "HokuyoLidar"
    assert type(out.daemon.devices.drive).__name__ == "CanDrive"
    s = out.summary
    assert s["collisions"] == 0
    assert s["fixes"] >= 2 and s["max_localization_error_m"] < 0.025
    assert s["sweeps"] >= 1
    # The rover drove on CAN commands (it moved, by ground truth), and odometry came back over CAN.
    xs = [x for x, _ in out.driven_xy]
    assert max(xs) - min(xs) > 0.3
    assert out.daemon.core.odometry is not None and abs(out.daemon.core.odometry.left_m) > 1.0


def test_duration_shorter_than_a_cycle_stops_at_the_duration() -> None:
    commands: list[tuple[float, float, float]] = []

    async def watch(d: Daemon, rig: SimRig) -> None:
        apply = rig.command_drive

        def command(t_s: float, left_m_s: float, right_m_s: float) -> None:
            commands.append((t_s, left_m_s, right_m_s))
            apply(t_s, left_m_s, right_m_s)

        rig.command_drive = command  # type: ignore[method-assign]

    out = _run(_config(2, mission={"duration_s": 40.0}), watch)
    s = out.summary
    # A cycle takes about two minutes: the first one is cut at 40 s, not run to its end.
    assert s["mission_s"] == pytest.approx(40.0, abs=0.5)
    assert s["sim_s"] < 45.0
    assert s["cycles"] == 0 and s["success"] is False
    assert s["ended"].startswith("time budget used: stopped at 40 s during ")
    assert out.mission.states[-2][1] == "stopped"
    # The wheels were driving before the deadline and got zero at it.
    assert any(abs(left) + abs(right) > 0.05 for _, left, right in commands)
    assert commands[-1][1:] == (0.0, 0.0)
