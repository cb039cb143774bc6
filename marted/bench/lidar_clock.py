"""The LIDAR client's scan times against a sensor whose crystal drifts and whose replies jitter.

:func:`run_clock_check` streams from the SCIP emulator on virtual time, through a sensor boot at
the start and an RB reboot halfway, and compares every received scan's host time with the true
time the emulator measured it at. Used by ``tests/protocol/test_hokuyo_clock.py`` (a short run)
and ``tools/lidar_clock_check.py`` (any length, 10 minutes by default).
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

import numpy as np

from marted.clock import LoopClock, run
from marted.config import Config

SCAN_GAP_S = 0.1  # consecutive true scan times farther apart than this start a new segment
SETTLE_S = 1.0  # the client's drift window fills in the first second of each segment


@dataclass(frozen=True)
class ClockCheck:
    """What a run measured (times in ms, errors are host time minus true time)."""

    duration_s: float
    wall_s: float
    scans_sent: int
    scans_received: int
    missing: int  # sent but never received, or received out of order
    segments: int  # streaming stretches: boot, then one after each reboot
    error_p50_ms: float
    error_p99_ms: float
    error_max_abs_ms: float
    protocol_errors: int
    checksum_errors: int
    reconnects: int
    boot_waits: int
    reboots: int
    scan_waits: int  # lidar.scan() timeouts while the sensor was away


    def lines(self) -> list[str]:
        return [
            f"simulated {self.duration_s:.0f} s in {self.wall_s:.1f} s wall; {self.segments} segments, "
            f"{self.reboots} reboot(s), {self.reconnects} reconnect(s), {self.boot_waits} boot wait(s), "
            f"{self.scan_waits} scan timeout(s) while away",
            f"scans sent {self.scans_sent}, received {self.scans_received}, missing {self.missing}",
            f"scan time error after {SETTLE_S:g} s: p50 {self.error_p50_ms:+.3f} ms, "
            f"p99 |err| {self.error_p99_ms:.3f} ms, max |err| {self.error_max_abs_ms:.3f} ms",
            f"protocol errors {self.protocol_errors}, checksum errors {self.checksum_errors}",
        ]


async def _check(duration_s: float, drift_ppm: float, send_delay_ms: tuple[float, float],
                 boot_s: float, seed: int) -> ClockCheck:
    from marted.drivers.hokuyo.client import HokuyoLidar
    from marted.drivers.hokuyo.emulator import ScipEmulator, SyntheticScanSource
    from marted.errors import DeviceError

    wall0 = time.monotonic()
    clock = LoopClock(asyncio.get_running_loop())
    emulator = ScipEmulator(SyntheticScanSource(clock), clock, boot_s=boot_s, drift_ppm=drift_ppm,
                            send_delay_ms=send_delay_ms, seed=seed, scan_log=1 << 20,
                            counter_start_ms=(1 << 24) - 30_000)  # the counter wraps 30 s in
    _, port = await emulator.start()
    config = Config().with_updates(lidar={
        "host": "127.0.0.1", "port": port, "silence_timeout_ms": 3000, "boot_timeout_ms": int(boot_s * 1000) + 5000,
        "reconnect_initial_ms": 50, "reconnect_max_ms": 400})
    lidar = HokuyoLidar(config, clock)
    received: list[tuple[int, float]] = []
    t0_s = clock.now_s()
    try:
        await lidar.start()
        rebooted = False
        waits = 0
        while clock.now_s() - t0_s < duration_s:
            try:
                scan = await lidar.scan()
            except DeviceError:
                waits += 1  # the sensor is rebooting: the consumer waits on, as the daemon does
                continue
            received.append((scan.device_t_ms, scan.t_s))
            if not rebooted and clock.now_s() - t0_s >= 0.5 * duration_s:
                rebooted = True
                await lidar.reboot()
    finally:
        await lidar.stop()
        await emulator.stop()
    sent = list(emulator.scan_log)
    # Every scan sent arrives, in order: match them one by one by their stamps.
    errors_ms: list[float] = []
    missing = 0
    j = 0
    seg_start_s = -1e9
    last_true_s = -1e9
    segments = 0
    for scan_sent in sent:
        if j < len(received) and received[j][0] == scan_sent.counter_ms:
            if scan_sent.t_true_s - last_true_s > SCAN_GAP_S:
                seg_start_s = scan_sent.t_true_s
                segments += 1
            last_true_s = scan_sent.t_true_s
            if scan_sent.t_true_s - seg_start_s >= SETTLE_S:
                errors_ms.append((received[j][1] - scan_sent.t_true_s) * 1000.0)
            j += 1
        elif j >= len(received):
            break  # sent while the test was stopping
        else:
            missing += 1
    missing += len(received) - j
    err = np.asarray(errors_ms) if errors_ms else np.asarray([np.nan])
    return ClockCheck(
        duration_s=clock.now_s() - t0_s, wall_s=time.monotonic() - wall0, scans_sent=len(sent),
        scans_received=len(received), missing=missing, segments=segments,
        error_p50_ms=float(np.median(err)), error_p99_ms=float(np.percentile(np.abs(err), 99)),
        error_max_abs_ms=float(np.max(np.abs(err))), protocol_errors=lidar.stats.protocol_errors,
        checksum_errors=lidar.stats.checksum_errors, reconnects=lidar.stats.reconnects,
        boot_waits=lidar.stats.boot_waits, reboots=emulator.stats.reboots, scan_waits=waits)


def run_clock_check(duration_s: float = 600.0, *, drift_ppm: float = 50.0,
                    send_delay_ms: tuple[float, float] = (0.5, 0.4), boot_s: float = 2.0,
                    seed: int = 0) -> ClockCheck:
    """Stream for ``duration_s`` of virtual time (an RB reboot halfway) and score the scan times."""
    if not duration_s > 2.0 * (boot_s + SETTLE_S + 2.0):
        raise ValueError(f"duration_s must leave time for two boots and settling (got {duration_s})")
    result: ClockCheck = run(_check(duration_s, drift_ppm, send_delay_ms, boot_s, seed), virtual=True)
    return result
