"""Bench cases of the whole daemon: a simulated mission's wall time, real-time task lateness."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import TYPE_CHECKING

from marted.bench import BenchCase


def _mission_10min() -> Callable[[], object]:
    from marted import clock
    from marted.config import load
    from marted.simrun import run_mission

    # Seed 0 runs the whole 10 minutes (five dig-and-dump cycles).
    config = load("configs/sim.toml").with_updates(sim={"seed": 0})
    return lambda: clock.run(run_mission(config), virtual=True)


def _mission_120s(record: bool) -> Callable[[], Callable[[], object]]:
    def setup() -> Callable[[], object]:
        import tempfile
        from pathlib import Path

        from marted import clock
        from marted.config import load
        from marted.simrun import run_mission

        config = load("configs/sim.toml").with_updates(sim={"seed": 2}, mission={"duration_s": 120.0})
        tmp = Path(tempfile.mkdtemp(prefix="marted-bench-mission-"))

        def run() -> object:
            return clock.run(run_mission(config, record_dir=tmp if record else None), virtual=True)

        return run

    return setup


def _efficiency(seeds: tuple[int, ...]) -> Callable[[], Callable[[], list[float]]]:
    """Mission efficiency (cycle lower bound / actual, :mod:`marted.efficiency`) of full
    10-minute missions on fixed seeds: how close the mission drives to its kinematic limit."""
    def setup() -> Callable[[], list[float]]:
        from marted import clock
        from marted.config import load
        from marted.simrun import run_mission

        def run() -> list[float]:
            out = []
            for seed in seeds:
                config = load("configs/sim.toml").with_updates(sim={"seed": seed})
                out.append(float(clock.run(run_mission(config), virtual=True).summary["efficiency"]))
            return out

        return run

    return setup


def _realtime_lateness() -> Callable[[], list[float]]:
    """Attitude-task lateness (ms) over the first 40 s of a real-time mission.

    Those 40 s hold the gyro zeroing, the initial fix, a 100-scan sweep with detection and
    planning in the executor, and driving: the 16 ms loop must keep up while they run.
    """
    from marted import clock
    from marted.config import load
    from marted.simrun import run_mission

    config = load("configs/sim.toml").with_updates(sim={"seed": 2}, mission={"duration_s": 40.0})

    def run() -> list[float]:
        out = clock.run(run_mission(config), virtual=False)
        lateness = list(out.daemon.metrics.attitude_lateness_ms)
        expected = out.summary["sim_s"] / (config.imu.data_interval_ms / 1000.0)
        lost = expected - out.daemon.metrics.imu_samples
        if lost > 2:  # the first and last sample may fall outside the run
            raise RuntimeError(f"{lost:.0f} IMU samples lost in real time")
        return lateness

    return run


if TYPE_CHECKING:
    from marted.messages import OccupancyGrid, Waypoint

    Query = tuple[OccupancyGrid, Waypoint, tuple[float, float], float | None]


def _mission_plan_queries() -> list[Query]:
    """Every planning query of a seeded 300 s simulated mission, in order, with its grid."""
    from marted import clock
    from marted.config import load
    from marted.planning.replan import Replanner
    from marted.simrun import run_mission

    queries: list[Query] = []
    original = Replanner.plan

    def recording(self: Replanner, grid: OccupancyGrid, start: Waypoint, goal_xy: tuple[float, float],
                  goal_yaw_rad: float | None = None) -> object:
        queries.append((grid, start, goal_xy, goal_yaw_rad))
        return original(self, grid, start, goal_xy, goal_yaw_rad)

    config = load("configs/sim.toml").with_updates(sim={"seed": 1}, mission={"duration_s": 300.0})
    Replanner.plan = recording  # type: ignore[assignment]
    try:
        clock.run(run_mission(config), virtual=True)
    finally:
        Replanner.plan = original  # type: ignore[method-assign]
    return queries


@functools.cache
def _mission_paired() -> dict[str, list[float]]:
    from marted.bench.cases_planning import paired_times
    from marted.config import load
    from marted.planning.warm import warm_up

    warm_up()
    config = load("configs/sim.toml")
    return paired_times(_mission_plan_queries(), config.rover, config.planning, passes=MISSION_PASSES)


def _mission_plans(key: str) -> Callable[[], Callable[[], object]]:
    """Every planning query of a real mission but its first, in mission order, through a
    Replanner (as the daemon plans) and from scratch, timed on the same call one after the
    other (:func:`~marted.bench.cases_planning.paired_times`); ``key`` picks the planner, or
    the per-call ratio."""
    def setup() -> Callable[[], object]:
        if key == "ratio":
            return lambda: _mission_paired()["ratio_sweep"]
        return lambda: _mission_paired()[f"{key}_sweep"] + _mission_paired()[f"{key}_new_field"]

    return setup


MISSION_PASSES = 10  # passes over the mission's queries (19 in 300 s)


CASES = [
    BenchCase("mission.sim_120s_wall", "s", _mission_120s(False), repeats=3,
              note="a 120 s simulated mission, no recording (CPU of the daemon and the simulator)"),
    BenchCase("mission.sim_120s_wall_recorded", "s", _mission_120s(True), repeats=3,
              note="the same with the MCAP flight recording: the ratio is the recording overhead"),
    BenchCase("mission.sim_10min_wall", "s", _mission_10min, repeats=3, goal=30.0,
              note="one 10-minute simulated mission in virtual time (issue 8 goal: <= 30 s)"),
    BenchCase("mission.efficiency", "x", _efficiency((0, 1, 2)), samples=True,
              note="efficiency (cycle bound / actual) of 10-minute missions, seeds 0-2 (issue 20: >= 0.90)"),
    BenchCase("mission.plans_scratch", "ms", _mission_plans("scratch"), samples=True,
              note="every planning query of a 300 s mission (seed 1), each from scratch (paired)"),
    BenchCase("mission.plans_replan", "ms", _mission_plans("replan"), samples=True,
              note="the same queries in order through one Replanner (the daemon's way), paired"),
    BenchCase("mission.plans_ratio", "x", _mission_plans("ratio"), samples=True,
              note="replan / scratch time of each of those queries (< 1: the replanner is faster)"),
    BenchCase("mission.realtime_attitude_lateness", "ms", _realtime_lateness, samples=True, goal=2.0,
              note="16 ms attitude task lateness, 40 s real-time run with sweep, detection, planning (p99 goal 2 ms)"),
]
