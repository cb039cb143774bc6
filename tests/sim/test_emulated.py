"""Missions through the emulators (the real drivers on the simulator): repeatable, like the plain one."""

from __future__ import annotations

import contextlib
import itertools
import math
import threading
from collections.abc import Iterator

from marted import clock
from marted.commands import default_config
from marted.simrun import SimOutcome, run_mission


@contextlib.contextmanager
def busy_thread() -> Iterator[None]:
    """A Python thread that keeps the interpreter busy (as a loaded machine delays a reader thread)."""
    stop = threading.Event()

    def spin() -> None:
        n = 0
        while not stop.is_set():
            n += 1

    thread = threading.Thread(target=spin, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


def through_emulators(config: object) -> SimOutcome:
    out: SimOutcome = clock.run(run_mission(config, through_emulators=True),  # type: ignore[arg-type]
                                virtual=True, real_io_grace_s=0.0005)
    return out


def test_through_emulators_is_repeatable_under_load_and_drives_as_the_plain_simulator() -> None:
    # Seed 8: the legs end where a terrain dip is at the detector's crater threshold, so a leg
    # that ends centimetres further on decides the mission.
    config = default_config().with_updates(sim={"seed": 8}, mission={"duration_s": 30.0})
    plain: SimOutcome = clock.run(run_mission(config), virtual=True)
    quiet = through_emulators(config)
    with busy_thread():
        loaded = through_emulators(config)
    # The CAN frames never wait for a thread. The LIDAR's scans come over TCP (real I/O), so a
    # fix on the move may be applied a drive period later under load (3 mm measured on seed 8).
    assert len(quiet.driven_xy) == len(loaded.driven_xy)
    assert max(math.dist(a, b) for a, b in zip(quiet.driven_xy, loaded.driven_xy, strict=True)) < 0.010
    # Where the rover stood (to sweep): a leg ends where it does on the plain simulator, but for
    # the odometry's age (CAN frames every 20 ms: 5 mm at 0.25 m/s). A command that waited for the
    # driver's periodic task ended the first leg 26 mm further on.
    plain_stops, stops = stands(plain.driven_xy), stands(quiet.driven_xy)
    assert len(plain_stops) >= 2 and len(stops) == len(plain_stops)
    assert math.dist(plain_stops[0], plain_stops[-1]) > 1.0, "the first leg should be driven within 30 s"
    apart_m = max(math.dist(a, b) for a, b in zip(stops, plain_stops, strict=True))
    assert apart_m < 0.012, f"through the emulators a leg ended {apart_m * 1000:.0f} mm off the plain run's"


def stands(path: list[tuple[float, float]], still_m: float = 0.0005) -> list[tuple[float, float]]:
    """The places of a sampled path where the rover stood for two samples or more, in order."""
    out: list[tuple[float, float]] = []
    run: list[tuple[float, float]] = []
    for a, b in itertools.pairwise(path):
        if math.dist(a, b) < still_m:
            run.append(b)
            continue
        if run:
            out.append((sum(x for x, _ in run) / len(run), sum(y for _, y in run) / len(run)))
        run = []
    if run:
        out.append((sum(x for x, _ in run) / len(run), sum(y for _, y in run) / len(run)))
    return out
