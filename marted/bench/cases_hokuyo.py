"""Bench cases of the Hokuyo driver: decoding one full MD scan (1081 steps, 3-char values)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from marted.bench import BenchCase
from marted.geometry import LIDAR_STEPS


def _setup_decode_md_scan() -> Callable[[], object]:
    # marted.drivers is mapped onto drivers/ by the package layout, which mypy cannot follow.
    from marted.drivers.hokuyo.codec import encode_values, md_params
    from marted.drivers.hokuyo.replies import encode_reply, parse_reply
    from marted.drivers.hokuyo.scans import decode_scan, distances_to_ranges, encode_scan_data

    rng = np.random.default_rng(0)
    mm = rng.integers(23, 30_000, size=LIDAR_STEPS)
    mm[rng.random(LIDAR_STEPS) < 0.05] = 1  # some "no object" steps
    echo = ("MD" + md_params(0, LIDAR_STEPS - 1)).encode("ascii")
    raw = encode_reply(echo, "99", encode_scan_data(12_345_678, encode_values(mm, 3)))

    def decode() -> object:
        # What the client does per streamed scan: frame check, sums, values, metres and codes.
        data = decode_scan(parse_reply(raw))
        return distances_to_ranges(data.values)

    check_m, _ = distances_to_ranges(decode_scan(parse_reply(raw)).values)
    if not np.allclose(check_m[mm >= 23], mm[mm >= 23] * 1e-3):
        raise AssertionError("bench input does not decode to its own distances")
    return decode


CASES: list[BenchCase] = [
    BenchCase("hokuyo.decode_md_scan", "us", _setup_decode_md_scan, repeats=2000, goal=200.0,
              note="parse + checksum + decode one 1081-step MD reply (3243 chars, 51 lines) to metres"),
]
