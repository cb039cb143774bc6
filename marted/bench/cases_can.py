"""Bench cases of the CAN drive codec: one command frame encoded, one odometry frame decoded."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from marted.bench import BenchCase

_DBC = Path(__file__).resolve().parents[2] / "configs" / "marted_drive.dbc"


def _codec() -> Any:
    # marted.drivers is mapped onto drivers/ by the package layout, which mypy cannot follow.
    from marted.drivers.can.codec import DriveCodec

    return DriveCodec.from_file(_DBC)


def _setup_encode_command() -> Callable[[], object]:
    codec = _codec()
    counter = iter(range(1 << 30))

    def encode() -> object:
        # What the drive task does every 50 ms: clamp, encode, counter and CRC.
        return codec.encode_command(0.31, -0.27, True, next(counter))

    if codec.decode(0x100, encode()).left_m_s != 0.31:
        raise AssertionError("bench command does not round-trip")
    return encode


def _setup_decode_odometry() -> Callable[[], object]:
    codec = _codec()
    data = codec.encode_odometry(123.456, -78.9, 7)

    def decode() -> Any:
        # What the reader does for every 20 ms odometry frame: CRC check and signal decode.
        return codec.decode(0x181, data)

    if decode().left_m != 123.456:
        raise AssertionError("bench odometry does not round-trip")
    return decode


CASES: list[BenchCase] = [
    BenchCase("can.encode_command", "us", _setup_encode_command, repeats=2000,
              note="DriveCommand: clamp + cantools encode + CRC-8"),
    BenchCase("can.decode_odometry", "us", _setup_decode_odometry, repeats=2000,
              note="WheelOdometry: CRC-8 check + cantools decode"),
]
