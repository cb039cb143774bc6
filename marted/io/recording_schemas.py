"""The flight recording's channels: topic schemas (Foxglove protobuf or marted JSON) and errors.

Shared by the writer (:mod:`marted.io.recorder`), the reader (:mod:`marted.io.recording`) and
the live view. Every JSON field's description carries its unit.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

from mcap_protobuf.schema import build_file_descriptor_set

from marted.errors import BadInput, MartedError
from marted.io import foxglove as fx

MCAP_MAGIC = b"\x89MCAP0\r\n"


class RecorderError(MartedError):
    """The recording cannot start (directory not writable, bad file)."""


class RecordingFileError(RecorderError, BadInput):
    """A recording that cannot be read: missing, not MCAP, or corrupt before its end."""


@dataclass(frozen=True, slots=True)
class ChannelSchema:
    """How one channel is encoded: the MCAP schema record and the message encoding."""

    name: str
    encoding: str  # schema encoding: "protobuf" or "jsonschema"
    data: bytes
    message_encoding: str  # "protobuf" or "json"



def _protobuf_schema(cls: Any) -> ChannelSchema:
    return ChannelSchema(cls.DESCRIPTOR.full_name, "protobuf",
                         build_file_descriptor_set(cls).SerializeToString(), "protobuf")


def _json_schema(name: str, fields: dict[str, Any], description: str) -> ChannelSchema:
    doc = {"title": name, "description": description, "type": "object", "properties": fields}
    return ChannelSchema(name, "jsonschema", json.dumps(doc, separators=(",", ":")).encode(), "json")


_NUM: dict[str, Any] = {"type": ["number", "null"]}
_VEC3: dict[str, Any] = {"type": "array", "items": _NUM, "minItems": 3, "maxItems": 3}
_STR: dict[str, Any] = {"type": "string"}


def _n(description: str) -> dict[str, Any]:
    """A number field with its unit and meaning (null for NaN), as Foxglove shows it."""
    return {**_NUM, "description": description}


def _v3(description: str) -> dict[str, Any]:
    return {**_VEC3, "description": description}


# Angles are recorded in radians (what the code uses) and, for plotting, in degrees beside them.
SCHEMAS: dict[str, ChannelSchema] = {
    **{name: _protobuf_schema(cls) for name, cls in fx.MESSAGE_CLASSES.items()},
    "marted.ImuSample": _json_schema("marted.ImuSample", {
        "t_s": _n("s, daemon clock"), "device_t_ms": _n("ms, the IMU's own clock"),
        "accel_g": _v3("g, body x (forward), y (left), z (up); flat at rest (0, 0, -1)"),
        "gyro_dps": _v3("deg/s, right-handed about body x, y, z")},
        "Phidgets 1044 sample in device units; flat at rest accel_g reads (0, 0, -1)"),
    "marted.GimbalState": _json_schema("marted.GimbalState", {
        "t_s": _n("s"), "roll_rad": _n("rad, measured servo roll (outer)"),
        "pitch_rad": _n("rad, measured servo pitch (inner; positive: beam down)"),
        "target_roll_rad": _n("rad, commanded roll"), "target_pitch_rad": _n("rad, commanded pitch"),
        "roll_deg": _n("deg, roll_rad in degrees"), "pitch_deg": _n("deg, pitch_rad in degrees"),
        "target_roll_deg": _n("deg"), "target_pitch_deg": _n("deg")},
        "LIDAR mount servo angles (roll outer, pitch inner)"),
    "marted.Attitude": _json_schema("marted.Attitude", {
        "t_s": _n("s"), "roll_rad": _n("rad, body -> arena"), "pitch_rad": _n("rad"), "yaw_rad": _n("rad"),
        "roll_deg": _n("deg, roll_rad in degrees"), "pitch_deg": _n("deg"), "yaw_deg": _n("deg"),
        "gyro_bias_dps": _v3("deg/s, estimated gyro bias about body x, y, z"),
        "tilt_sigma_rad": _n("rad, 1-sigma tilt uncertainty"), "still": {"type": "boolean"}},
        "AHRS body -> arena attitude, R = Rz(yaw) Ry(pitch) Rx(roll)"),
    "marted.DriveCommand": _json_schema("marted.DriveCommand", {
        "t_s": _n("s"), "left_m_s": _n("m/s, left wheels (forward positive)"),
        "right_m_s": _n("m/s, right wheels")}, "skid-steer wheel speed command"),
    "marted.WheelOdometry": _json_schema("marted.WheelOdometry", {
        "t_s": _n("s"), "left_m": _n("m, cumulative left wheel travel"), "right_m": _n("m, right"),
        "left_m_s": _n("m/s, measured left wheel speed"), "right_m_s": _n("m/s, measured right wheel speed"),
        "faults": {"type": "array", "items": _STR}}, "cumulative wheel travel and speeds per side"),
    "marted.Sweep": _json_schema("marted.Sweep", {
        "t_s": _NUM, **{k: {"type": "array", "items": _NUM} for k in (
            "scan_t_s", "gimbal_roll_rad", "gimbal_pitch_rad", "x_m", "y_m", "z_m", "roll_rad", "pitch_rad",
            "yaw_rad")}},
        "per scan of one sweep: its time, gimbal angles and the body pose it was placed with"),
    "marted.ScanMotion": _json_schema("marted.ScanMotion", {
        "t_s": _NUM, "speed_m_s": _NUM, "yaw_rate_rad_s": _NUM, "lateral_m_s": _NUM},
        "the body's motion a fix's scan (stamped t_s) was deskewed with"),
    "marted.State": _json_schema("marted.State", {"t_s": _NUM, "state": _STR, "detail": _STR},
                                 "mission state change"),
    "marted.Truth": _json_schema("marted.Truth", {
        "t_s": _NUM, "x_m": _NUM, "y_m": _NUM, "yaw_rad": _NUM, "roll_rad": _NUM, "pitch_rad": _NUM},
        "simulator ground truth of the body pose in the arena frame"),
    "marted.LidarTruth": _json_schema("marted.LidarTruth", {"t_s": _NUM, "x_m": _NUM, "y_m": _NUM},
                                      "simulator ground truth of the LIDAR's position at a fix's scan time"),
}
