"""One simulated mission end to end: the daemon's own code on the simulated backends.

Used by ``marted sim`` and the sim tests. The simulator's ground truth is read only here, to
score the run (collisions, localization error, scan-plane tilt) against what the daemon
publishes on its bus; the daemon never sees it.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import signal
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from marted import topics
from marted.bus import Bus
from marted.clock import LoopClock
from marted.config import Config
from marted.daemon import Daemon
from marted.efficiency import cycle_bound_s, state_times_s
from marted.hal import open_devices
from marted.io import record_bus
from marted.io.grid import write_grid
from marted.messages import Cell
from marted.mission import Mission, MissionResult
from marted.sim.backends import factories
from marted.sim.dust import field_of
from marted.sim.rig import SimRig

log = structlog.get_logger(__name__)


@dataclass
class SimOutcome:
    summary: dict[str, Any]
    daemon: Daemon
    mission: MissionResult
    rig: SimRig
    driven_xy: list[tuple[float, float]]


class _TruthScores:
    """Each fix the daemon publishes against the simulator's truth at the scan's time."""

    def __init__(self, rig: SimRig, recorder: Any) -> None:
        self.rig, self.recorder = rig, recorder
        self.fix_errors_m: list[float] = []  # the LIDAR's fixed position vs its true one
        self.moving_fix_errors_m: list[float] = []  # of those, the scans taken on the move
        self.track_errors_m: list[float] = []  # the tracked body pose after the fix vs the truth now

    def on_fix(self, e: topics.FixEvent) -> None:
        _, p = self.rig.sensor_pose_at(e.scan.t_s)
        err_m = math.hypot(e.fix.x_m - float(p[0]), e.fix.y_m - float(p[1]))
        self.fix_errors_m.append(err_m)
        x0, y0, _, _, _, w0 = self.rig.pose_at(e.scan.t_s - 0.05)
        x1, y1, _, _, _, w1 = self.rig.pose_at(e.scan.t_s)
        if math.hypot(x1 - x0, y1 - y0) > 0.001 or abs(math.remainder(w1 - w0, math.tau)) > 0.001:
            self.moving_fix_errors_m.append(err_m)
        if self.recorder is not None:  # what the error was scored against, for marted plot
            self.recorder.lidar_truth(e.scan.t_s, float(p[0]), float(p[1]))
        if e.pose_after is not None:
            tr = self.rig.truth()
            self.track_errors_m.append(math.hypot(e.pose_after.x_m - tr.x_m, e.pose_after.y_m - tr.y_m))


def first_crossing_map(rig: SimRig, daemon: Daemon) -> dict[str, Any]:
    """The map as the rover first reaches the mining area, against the world's obstacles.

    A true obstacle is ``missed`` when the map saw its footprint (from at most
    ``mission.known_view_m``: the ground a later cycle drives over without sweeping) yet marks
    none of it, ``unseen`` when it never saw it; ``false_cells`` are obstacle cells farther than
    a cell from every true footprint (a crater's rim reaches 1.3 radii).
    """
    core, known_m = daemon.core, daemon.config.mission.known_view_m
    grid, fusion = core.grid, core.fusion
    res = grid.resolution_m
    rows, cols = grid.cells.shape
    cx = grid.origin_x_m + (np.arange(cols) + 0.5) * res
    cy = grid.origin_y_m + (np.arange(rows) + 0.5) * res
    marked = np.isin(grid.cells, (Cell.CONVEX, Cell.CONCAVE)) & ~fusion.fixed
    near_truth = np.zeros(marked.shape, dtype=bool)
    missed = unseen = 0
    world = rig.world
    for x, y, r, reach in ([(o.x_m, o.y_m, 0.5 * o.diameter_m, 0.5 * o.diameter_m) for o in world.rocks]
                           + [(o.x_m, o.y_m, 0.5 * o.diameter_m, 0.65 * o.diameter_m) for o in world.craters]):
        d = np.hypot(cx[None, :] - x, cy[:, None] - y)
        near_truth |= d <= reach + res
        foot = d <= r + 0.5 * res
        if not (marked & foot).any():
            if (foot & (fusion.range_m <= known_m)).any():
                missed += 1
            else:
                unseen += 1
    return {"obstacles": len(world.rocks) + len(world.craters), "missed": missed, "unseen": unseen,
            "false_cells": int((marked & ~near_truth).sum())}


def _efficiency(config: Config, result: MissionResult) -> dict[str, Any]:
    """The cycles against their lower bound (:mod:`marted.efficiency`) and time per state."""
    bounds = [cycle_bound_s(route_m, config) for _, _, route_m in result.cycle_log]
    actual = [end - start for start, end, _ in result.cycle_log]
    return {
        "cycle_s": [round(a, 1) for a in actual],
        "cycle_bound_s": [round(b, 1) for b in bounds],
        "cycle_route_m": [round(r, 2) for _, _, r in result.cycle_log],
        "efficiency": round(sum(bounds) / sum(actual), 3) if actual else math.nan,
        "cycle_efficiency": [round(b / a, 3) for b, a in zip(bounds, actual, strict=True)],
        "state_time_s": {k: round(v, 1) for k, v in sorted(state_times_s(result.states, result.mission_s).items())},
    }


def _true_scan_tilt_deg(rig: SimRig, t_s: float) -> float:
    R, _ = rig.sensor_pose_at(t_s)
    return math.degrees(math.acos(max(-1.0, min(1.0, float(R[2, 2])))))


async def run_mission(config: Config, *, through_emulators: bool = False,
                      hook: Callable[[Daemon, SimRig], Coroutine[Any, Any, None]] | None = None,
                      record_dir: Path | None = None) -> SimOutcome:
    """Run one mission on the running loop (virtual or real time) and score it.

    ``hook`` runs beside the mission (tests use it to press e-stop or watch the drive).
    """
    loop = asyncio.get_running_loop()
    clock = LoopClock(loop)
    rig = SimRig.from_config(config, clock)
    stack = None
    if through_emulators:
        from marted.emulated import EmulatorStack

        stack = EmulatorStack(config, clock, rig)
        config = await stack.start()
    devices = open_devices(config, clock, {"sim": factories(rig)})
    bus = Bus()
    recorder = None
    if record_dir is not None or config.live.enabled:
        from marted.io.recorder import Recorder

        # Without a record_dir the recorder writes no file and only feeds the live view.
        recorder = Recorder(config, clock, out_dir=record_dir)
        recorder.metadata("world", {"seed": str(config.sim.seed), "through_emulators": str(through_emulators),
                                    "world_json": json.dumps(rig.world.to_json(), sort_keys=True)})
        if record_dir is not None:
            recorder.open()
        recorder.attach_structlog()
        record_bus.attach(bus, recorder)
        if config.live.enabled:
            from marted.live import LiveServer

            live = LiveServer(config)
            live.start()  # a LiveError here is the caller's: it asked for the view
            recorder.add_sink(live)
            recorder.on_close(live.stop)
    # SIGINT/SIGTERM (Ctrl-C) end the mission like the service's stop does: the drive stops, the
    # recording is finished and the summary says "interrupted". A signal during the start-up
    # (compiling kernels) is taken once the loop runs again, and the mission then never starts.
    interrupted: list[str] = []
    mission_task: asyncio.Task[MissionResult] | None = None

    def on_signal(name: str) -> None:
        if not interrupted:
            log.warning("interrupted", signal=name)
        interrupted.append(name)
        if mission_task is not None:
            mission_task.cancel()

    signals: list[signal.Signals] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, on_signal, sig.name)
            signals.append(sig)
        except (ValueError, RuntimeError):  # not the main thread: the caller handles signals
            pass
    daemon = Daemon(config, devices, clock, bus=bus)
    scores = _TruthScores(rig, recorder)
    bus.subscribe(topics.FIX, scores.on_fix)
    daemon.warm_up()
    driven: list[tuple[float, float]] = []
    track_errors_m: list[float] = []  # the tracked pose against the truth, every 0.25 s
    first_map: dict[str, Any] | None = None
    tilts: list[float] = []
    await daemon.start()
    mission = Mission(daemon.primitives)

    async def sample_truth() -> None:
        nonlocal first_map
        while True:
            await asyncio.sleep(0.25)
            s = rig.truth()
            driven.append((s.x_m, s.y_m))
            if first_map is None and daemon.state_name == "dig":
                first_map = first_crossing_map(rig, daemon)
            tracked = daemon.core.pose()
            if tracked is not None:
                track_errors_m.append(math.hypot(tracked.x_m - s.x_m, tracked.y_m - s.y_m))
            if recorder is not None:
                recorder.truth(clock.now_s(), s.x_m, s.y_m, s.yaw_rad, s.roll_rad, s.pitch_rad)
            if daemon.primitives.level_intended:
                tilts.append(_true_scan_tilt_deg(rig, clock.now_s()))
            if dust is not None:  # the scoop raises dust while the mission digs or dumps
                dust.note(clock.now_s(), s.x_m, s.y_m, s.yaw_rad, float(rig.world.height_at(s.x_m, s.y_m)),
                          daemon.state_name in ("dig", "dump"))

    dust = field_of(rig)
    sampler = asyncio.create_task(sample_truth(), name="sim.truth")
    hook_task: asyncio.Task[None] | None = (
        asyncio.create_task(hook(daemon, rig), name="sim.hook") if hook is not None else None)
    wall0 = time.perf_counter()
    t0 = clock.now_s()
    try:
        if interrupted:
            result = mission.result
            result.ended = "interrupted"
        else:
            mission_task = asyncio.create_task(mission.run(), name="sim.mission")
            try:
                result = await mission_task
            except asyncio.CancelledError:
                if not interrupted:
                    raise
                result = mission.result  # the mission recorded "interrupted" as it stopped
    finally:
        for sig in signals:
            loop.remove_signal_handler(sig)
        for task in (sampler, hook_task):
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        await daemon.stop()
        if stack is not None:
            await stack.stop()
        if recorder is not None:
            recorder.close()
    wall_s = time.perf_counter() - wall0
    m = daemon.metrics
    collisions = [{"t_s": round(c.t_s - t0, 2), "kind": c.kind, "x_m": round(c.x_m, 3), "y_m": round(c.y_m, 3)}
                  for c in rig.collisions]
    summary: dict[str, Any] = {
        "success": result.cycles >= 1 and not collisions and not interrupted,
        "cycles": result.cycles,
        "regolith_kg": result.regolith_kg,
        "collisions": len(collisions),
        "collision_events": collisions,
        "mission_s": round(result.mission_s, 2),
        "ended": result.ended,
        "signal": interrupted[0] if interrupted else None,
        # The localizer's error: each fix (the LIDAR's pose) against the LIDAR's true position.
        "max_localization_error_m": round(max(scores.fix_errors_m, default=math.nan), 4),
        "rms_localization_error_m": round(math.sqrt(float(np.mean(np.square(scores.fix_errors_m))))
                                          if scores.fix_errors_m else math.nan, 5),
        "max_tracking_error_m": round(max(scores.track_errors_m, default=math.nan), 4),
        # Between fixes too: the tracked pose against the truth every 0.25 s of the mission.
        "p99_tracking_error_m": round(float(np.percentile(track_errors_m, 99)) if track_errors_m else math.nan, 4),
        "first_crossing_map": first_map,
        "moving_fixes": m.moving_fixes,
        "p99_moving_fix_error_m": round(float(np.percentile(scores.moving_fix_errors_m, 99))
                                        if scores.moving_fix_errors_m else math.nan, 4),
        "max_scan_tilt_deg": round(max(tilts, default=math.nan), 3),
        "p99_scan_tilt_deg": round(float(np.percentile(tilts, 99)) if tilts else math.nan, 3),
        **_efficiency(config, result),
        "fixes": m.fixes,
        "fixes_rejected": m.fixes_rejected,
        "sweeps": m.sweeps,
        "plans": m.plans,
        "safe_stops": [{"t_s": round(t, 2), "reason": r} for t, r in result.safe_stops],
        "recoveries": result.recoveries,
        # Echoes the daemon judged dust, and first echoes it dropped for them (marted.perception.echo).
        "dust_echoes_seen": daemon.core.echo_filter.seen,
        "dust_echoes_rejected": daemon.core.echo_filter.rejected,
        "imu_samples": m.imu_samples,
        "imu_rejected": m.imu_rejected,
        "task_overruns": {k: v.overruns for k, v in daemon.runner.stats.items()},
        "seed": config.sim.seed,
        "through_emulators": through_emulators,
        "recording": list(recorder.stats().files) if recorder is not None else [],
        "sim_s": round(clock.now_s() - t0, 2),
        "wall_s": round(wall_s, 2),
    }
    return SimOutcome(summary, daemon, result, rig, driven)


def render_map(outcome: SimOutcome, stem: Path, formats: tuple[str, ...] = ("png",),
               px_per_m: float = 100.0) -> list[Path]:
    """The arena with the true obstacles, the detected map, planned paths and the driven path."""
    from matplotlib.colors import ListedColormap

    from marted.figures import save
    from marted.sim.render import legend_outside, world_figure

    s = outcome.summary
    fig, ax = world_figure(outcome.rig.world, px_per_m, title=(
        f"seed {s['seed']}: {s['cycles']} cycles, {s['collisions']} collisions, mission {s['mission_s']:.0f} s, "
        f"max fix error {1000 * s['max_localization_error_m']:.1f} mm"))
    grid = outcome.daemon.core.grid
    res = grid.resolution_m
    # What the rover mapped beyond the known arena: convex red, concave blue, unknown grey.
    changed = grid.cells != outcome.daemon.core.base_grid.cells
    classes = np.full(grid.cells.shape, np.nan)
    for k, cls in enumerate((Cell.CONVEX, Cell.CONCAVE, Cell.UNKNOWN)):
        classes[changed & (grid.cells == cls)] = k
    colours = ((0.9, 0.12, 0.12), (0.12, 0.24, 0.9), (0.47, 0.47, 0.47))
    ax.imshow(classes, origin="lower", cmap=ListedColormap(colours), vmin=-0.5, vmax=2.5, alpha=0.45,
              interpolation="nearest", zorder=1, extent=(
                  grid.origin_x_m, grid.origin_x_m + grid.cells.shape[1] * res,
                  grid.origin_y_m, grid.origin_y_m + grid.cells.shape[0] * res))
    for colour, name in zip(colours, ("mapped convex", "mapped concave", "mapped unknown"), strict=True):
        ax.plot([], [], "s", color=colour, alpha=0.6, label=name)
    paths = outcome.daemon.metrics.planned_paths
    for k, path_xy in enumerate(paths):
        if len(path_xy) >= 2:
            xy = np.asarray(path_xy)
            ax.plot(xy[:, 0], xy[:, 1], color=(1.0, (120 + 120 * k / max(1, len(paths) - 1)) / 255, 0.0), lw=1.5,
                    marker="o", ms=3, zorder=6, label="planned paths" if k == 0 else None)
    if len(outcome.driven_xy) >= 2:
        xy = np.asarray(outcome.driven_xy)
        ax.plot(xy[:, 0], xy[:, 1], color="black", lw=1.5, zorder=7, label="driven (truth)")
    legend_outside(ax)
    return save(fig, stem, formats)


def write_outputs(outcome: SimOutcome, out_dir: Path, formats: tuple[str, ...] = ("png",)) -> None:
    from marted.figures import FiguresUnavailable

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "summary.json").write_text(json.dumps(outcome.summary, indent=2) + "\n", encoding="utf-8")
    try:
        render_map(outcome, out_dir / "map", formats)
    except FiguresUnavailable as err:  # a rover install without the plots extra: the rest still counts
        log.warning("no_map_figure", error=str(err))
    # The map the rover built, in the format ``marted plan --map`` reads (ROS map_server + classes).
    write_grid(out_dir / "grid.yaml", outcome.daemon.core.grid)
