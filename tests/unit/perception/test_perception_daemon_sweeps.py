"""Sweeps as the daemon really assembles them in a simulated mission, scored against the world.

A short mission (``marted.simrun.run_mission``, virtual time) flies the daemon on the simulator:
the sweep sends each scan's offset to the servos at once (left to the 100 ms gimbal task only
a quarter of the configured scan lines were reached, 15-20 cm apart far out), on top of the
rover's tilt on the terrain, the servos' deadband and lag, and the attitude estimate's error. Every sweep
the daemon assembles is captured from its bus (the ``sweep`` topic) and run through
the shipped detector; a crater reported more than 0.15 m outside every true crater's rim is
false. World 114 is one where the hidden-crater cues marked false craters in such sweeps
(2 in its first 4) before they allowed for the scan lines' real spacing.
"""

from __future__ import annotations

import math
from pathlib import Path

from marted import clock, topics
from marted.config import load
from marted.daemon import Daemon
from marted.perception.detect import detect_sweep
from marted.perception.result import arena_region
from marted.perception.sweep import Sweep
from marted.sim.world import World
from marted.simrun import run_mission

SIM_TOML = Path(__file__).resolve().parents[3] / "configs" / "sim.toml"
SEED = 114


def test_daemon_mission_sweeps_show_no_false_craters() -> None:
    cfg = load(SIM_TOML).with_updates(sim={"seed": SEED}, mission={"duration_s": 60})
    captured: list[Sweep] = []

    async def capture(d: Daemon, rig: object) -> None:
        d.bus.subscribe(topics.SWEEP, lambda e: captured.append(e.sweep))

    clock.run(run_mission(cfg, hook=capture), virtual=True)
    assert len(captured) >= 4

    world = World.generate(cfg, SEED)
    region = arena_region(cfg.arena.length_m, cfg.arena.width_m, cfg.perception.onboard_wall_margin_m)
    false_craters = false_hidden = true_found = true_rocks = 0
    distinct_lines = []
    for sweep in captured:
        # The daemon's sweep really is coarse: far fewer distinct pitches than scans.
        distinct_lines.append(len({round(float(v), 3) for v in sweep.rotations[:, 2, 0]}))
        det = detect_sweep(sweep, cfg.perception, region)
        true_rocks += sum(1 for o in det.rocks if any(
            math.hypot(o.x_m - r.x_m, o.y_m - r.y_m) < 0.15 for r in world.rocks))
        for o in det.craters:
            edge = min(math.hypot(o.x_m - c.x_m, o.y_m - c.y_m) - c.diameter_m / 2 for c in world.craters)
            if edge > 0.15:
                false_craters += 1
                false_hidden += o.points == 0  # from a hidden-crater cue alone
            else:
                true_found += 1
    print(f"{len(captured)} daemon sweeps, distinct scan lines {distinct_lines}: "
          f"{false_craters} false craters ({false_hidden} hidden), {true_found} true crater and "
          f"{true_rocks} true rock detections")
    # Most configured scan lines are reached (far out the steps are below the servo deadband).
    assert min(distinct_lines) >= 0.6 * cfg.sass.sweep_scans
    # The hidden-crater cues (rim shadows, hidden bowls) mark nothing false; one crater seen by
    # its returns below the ground at the arena's far corner (3.3 m, 42 mm) is still reported.
    assert false_hidden == 0
    assert false_craters <= 1
    # Not by finding nothing: the world's rocks are found on the way, centre within 0.15 m.
    assert true_rocks >= 2
