"""Flight recording: everything the daemon reads and decides, as MCAP that Foxglove opens as is.

Foxglove's well-known schemas (protobuf) where one fits, marted's own JSON schemas with units
otherwise (:mod:`marted.io.recording_schemas`); the channel list and what each holds is in
``docs/recording.md``. Every file starts with metadata (version, effective config, seed, world).
Crash safety: messages collect in a small chunk flushed at least every ``recording.flush_ms``,
so ``kill -9`` loses at most that and the rest reads back (:mod:`marted.io.recording`). Files
rotate by size and age; a write error never reaches the caller: it is logged, the dropped
messages are counted and a new file is tried at most every 5 s.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime
import json
import logging
import math
import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO, Protocol

from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from mcap.writer import CompressionType, Writer

from marted.clock import Clock
from marted.config import Config, state_path
from marted.io import foxglove as fx
from marted.io.record_log import RecorderLogHandler
from marted.io.recording_schemas import SCHEMAS, ChannelSchema, RecorderError
from marted.messages import (
    Attitude,
    DriveCommand,
    GimbalState,
    ImuSample,
    LidarScan,
    Obstacle,
    OccupancyGrid,
    PointCloud,
    Pose2D,
    Waypoint,
    WheelOdometry,
)

if TYPE_CHECKING:
    from marted.perception.sweep import BodyPose

_log = logging.getLogger(__name__)

# Chunks stay small so that a crash loses little and each flush compresses quickly.
CHUNK_BYTES = 256 * 1024
RETRY_AFTER_ERROR_S = 5.0


class Sink(Protocol):
    """Receives every encoded message (the live view is one)."""

    def message(self, topic: str, schema: ChannelSchema, log_time_ns: int, data: bytes) -> None: ...


@dataclass(frozen=True, slots=True)
class RecorderStats:
    files: tuple[str, ...]
    messages: int
    bytes_written: int
    dropped: int
    last_error: str
    sink_errors: int = 0


def _deg(rad: float) -> float:
    return math.degrees(rad)


def _finite(v: Any) -> Any:
    """JSON has no NaN: non-finite numbers become null (the schema allows it)."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, tuple | list):
        return [_finite(x) for x in v]
    return v


def _json(doc: dict[str, Any]) -> bytes:
    return json.dumps({k: _finite(v) for k, v in doc.items()}, separators=(",", ":"), allow_nan=False).encode()


class Recorder:
    """Writes the daemon's messages to rotating MCAP files and hands them to sinks.

    Not a task: every method encodes and writes at once and returns; calls may come from the
    event loop and from logging threads (a lock serializes them).
    """

    def __init__(self, config: Config, clock: Clock, out_dir: Path | None = None) -> None:
        self._cfg = config.recording
        self._clock = clock
        self._dir = out_dir if out_dir is not None else state_path(config, self._cfg.dir)
        self._only = frozenset(self._cfg.channels)
        self._lock = threading.RLock()
        self._in_write = False  # guards against a log line about the recorder recursing into it
        self._sinks: list[Sink] = []
        self._on_close: list[Callable[[], None]] = []
        self._file: BinaryIO | None = None
        self._writer: Writer | None = None
        self._channel_ids: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        self._file_start_s = 0.0
        self._last_flush_s = 0.0
        self._retry_at_s = -math.inf
        self._files: list[str] = []
        self._messages = 0
        self._bytes_closed = 0
        self._dropped = 0
        self._sink_errors = 0
        self._last_error = ""
        self._handler: logging.Handler | None = None
        self._opened = False
        self._seq = 0
        # MCAP metadata records, written at the start of every file (rotated ones too).
        import marted

        self._metadata: dict[str, dict[str, str]] = {"marted": {
            "version": marted.__version__,
            "config_json": config.model_dump_json(),
            "seed": str(config.sim.seed),
            "backends": json.dumps(config.backends.model_dump(mode="json"), sort_keys=True),
        }}

    # -- lifecycle ---------------------------------------------------------------------------

    @property
    def recording(self) -> bool:
        return self._writer is not None

    @property
    def path(self) -> Path | None:
        return Path(self._files[-1]) if self._writer is not None and self._files else None

    def add_sink(self, sink: Sink) -> None:
        self._sinks.append(sink)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        """An MCAP metadata record in the current file and in every file after it (e.g. ``world``)."""
        with self._lock:
            self._metadata[name] = dict(data)
            if self._writer is not None:
                try:
                    self._writer.add_metadata(name, self._metadata[name])
                except (OSError, ValueError) as err:
                    self._last_error = f"metadata {name}: {err}"
                    _log.error("recording: %s", self._last_error)

    def on_close(self, callback: Callable[[], None]) -> None:
        """Call ``callback`` once the recording is closed (a sink that owns a server stops it)."""
        self._on_close.append(callback)

    def open(self) -> None:
        """Create the directory and the first file; raises :class:`RecorderError` if impossible."""
        with self._lock:
            self._opened = True
            if not self._cfg.enabled or self._writer is not None:
                return
            try:
                self._dir.mkdir(parents=True, exist_ok=True)
                self._start_file()
            except OSError as err:
                raise RecorderError(f"cannot record to {self._dir}: {err.strerror or err}") from err

    def close(self) -> None:
        """Write the summary of the current file and close it (idempotent)."""
        with self._lock:
            if self._handler is not None:
                logging.getLogger().removeHandler(self._handler)
                self._handler = None
            self._opened = False
            self._finish_file()
            callbacks, self._on_close = self._on_close, []
        for callback in callbacks:
            callback()

    def __enter__(self) -> Recorder:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def stats(self) -> RecorderStats:
        with self._lock:
            current = self._file.tell() if self._file is not None else 0
            return RecorderStats(tuple(self._files), self._messages, self._bytes_closed + current,
                                 self._dropped, self._last_error, self._sink_errors)

    def tick(self) -> None:
        """Flush the open chunk if ``flush_ms`` has passed; rotate if due. Call when idle."""
        with self._lock:
            now = self._clock.now_s()
            if self._writer is not None and now - self._last_flush_s >= self._cfg.flush_ms / 1000.0:
                self._flush(now)
            self._maybe_rotate(now)

    async def flush_task(self) -> None:
        """Run :meth:`tick` every ``flush_ms`` until cancelled (a daemon task)."""
        period_s = self._cfg.flush_ms / 1000.0
        while True:
            await asyncio.sleep(period_s)
            self.tick()

    def attach_structlog(self) -> logging.Handler:
        """Route every log line (structlog renders through stdlib logging) to ``/log``."""
        with self._lock:
            if self._handler is None:
                self._handler = RecorderLogHandler(self, self._clock)
                logging.getLogger().addHandler(self._handler)
            return self._handler

    # -- messages ----------------------------------------------------------------------------

    def imu(self, s: ImuSample) -> None:
        if self._wants("/imu"):
            self._write("/imu", "marted.ImuSample", _json({
                "t_s": s.t_s, "device_t_ms": s.device_t_ms, "accel_g": s.accel_g, "gyro_dps": s.gyro_dps}))

    def gimbal(self, s: GimbalState) -> None:
        if self._wants("/gimbal"):
            self._write("/gimbal", "marted.GimbalState", _json({
                "t_s": s.t_s, "roll_rad": s.roll_rad, "pitch_rad": s.pitch_rad,
                "target_roll_rad": s.target_roll_rad, "target_pitch_rad": s.target_pitch_rad,
                "roll_deg": _deg(s.roll_rad), "pitch_deg": _deg(s.pitch_rad),
                "target_roll_deg": _deg(s.target_roll_rad), "target_pitch_deg": _deg(s.target_pitch_rad)}))

    def attitude(self, a: Attitude) -> None:
        if self._wants("/attitude"):
            self._write("/attitude", "marted.Attitude", _json({
                "t_s": a.t_s, "roll_rad": a.roll_rad, "pitch_rad": a.pitch_rad, "yaw_rad": a.yaw_rad,
                "roll_deg": _deg(a.roll_rad), "pitch_deg": _deg(a.pitch_rad), "yaw_deg": _deg(a.yaw_rad),
                "gyro_bias_dps": a.gyro_bias_dps, "tilt_sigma_rad": a.tilt_sigma_rad, "still": a.still}))

    def scan(self, s: LidarScan, frame_id: str = "lidar") -> None:
        if self._wants("/scan"):
            self._write("/scan", "foxglove.LaserScan", fx.laser_scan(s, frame_id).SerializeToString())

    def pose(self, p: Pose2D, channel: str = "/pose") -> None:
        if self._wants(channel):
            self._write(channel, "foxglove.PoseInFrame", fx.pose_in_frame(p).SerializeToString())

    def transform(self, t_s: float, parent: str, child: str, xyz: Sequence[float], rpy: Sequence[float]) -> None:
        if self._wants("/tf"):
            self._write("/tf", "foxglove.FrameTransform",
                        fx.frame_transform(t_s, parent, child, xyz, rpy).SerializeToString())

    def cloud(self, c: PointCloud) -> None:
        if self._wants("/cloud"):
            self._write("/cloud", "foxglove.PointCloud", fx.point_cloud(c).SerializeToString())

    def grid(self, g: OccupancyGrid) -> None:
        if self._wants("/grid"):
            self._write("/grid", "foxglove.Grid", fx.grid(g).SerializeToString())

    def plan(self, t_s: float, waypoints: Sequence[Waypoint], channel: str = "/plan", *,
             start: Waypoint | None = None, goal_yaw_rad: float | None = None) -> None:
        if self._wants(channel):
            scene = fx.plan_scene(t_s, waypoints, channel.strip("/") or "plan")
            if start is not None:
                # The request as well as the answer, so a replay can ask the planner again.
                query = {"start_x_m": start.x_m, "start_y_m": start.y_m, "start_yaw_rad": start.yaw_rad,
                         "goal_yaw_rad": goal_yaw_rad}
                for entity in scene.entities:
                    entity.metadata.extend(KeyValuePair(key=k, value=repr(v)) for k, v in query.items())
            self._write(channel, "foxglove.SceneUpdate", scene.SerializeToString())

    def sweep(self, t_s: float, scans: Sequence[LidarScan], bodies: Sequence[BodyPose]) -> None:
        """The scans of one sweep with the body pose each was placed with (``bodies[i]`` for ``scans[i]``)."""
        if self._wants("/sweep"):
            self._write("/sweep", "marted.Sweep", _json({
                "t_s": t_s, "scan_t_s": [s.t_s for s in scans],
                "gimbal_roll_rad": [s.gimbal_roll_rad for s in scans],
                "gimbal_pitch_rad": [s.gimbal_pitch_rad for s in scans],
                **{k: [float(getattr(b, k)) for b in bodies]
                   for k in ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")}}))

    def obstacles(self, t_s: float, obstacles: Sequence[Obstacle]) -> None:
        if self._wants("/obstacles"):
            self._write("/obstacles", "foxglove.SceneUpdate", fx.obstacles_scene(t_s, obstacles).SerializeToString())

    def drive(self, c: DriveCommand) -> None:
        self.json("/drive", "marted.DriveCommand", {"t_s": c.t_s, "left_m_s": c.left_m_s, "right_m_s": c.right_m_s})

    def odometry(self, o: WheelOdometry) -> None:
        if self._wants("/odometry"):
            self._write("/odometry", "marted.WheelOdometry", _json({
                "t_s": o.t_s, "left_m": o.left_m, "right_m": o.right_m, "left_m_s": o.left_m_s,
                "right_m_s": o.right_m_s, "faults": list(o.faults)}))

    def state(self, t_s: float, state: str, detail: str = "") -> None:
        self.json("/state", "marted.State", {"t_s": t_s, "state": state, "detail": detail})

    def log(self, t_s: float, level: str, name: str, message: str) -> None:
        if self._wants("/log"):
            self._write("/log", "foxglove.Log", fx.log(t_s, level, name, message).SerializeToString())

    def truth(self, t_s: float, x_m: float, y_m: float, yaw_rad: float, roll_rad: float, pitch_rad: float) -> None:
        self.json("/truth", "marted.Truth", {"t_s": t_s, "x_m": x_m, "y_m": y_m, "yaw_rad": yaw_rad,
                                             "roll_rad": roll_rad, "pitch_rad": pitch_rad})

    def json(self, topic: str, schema: str, doc: dict[str, Any]) -> None:
        """A JSON message on ``topic`` with one of the ``marted.*`` schemas."""
        if self._wants(topic):
            self._write(topic, schema, _json(doc))

    def lidar_truth(self, t_s: float, x_m: float, y_m: float) -> None:
        self.json("/truth/lidar", "marted.LidarTruth", {"t_s": t_s, "x_m": x_m, "y_m": y_m})

    # -- internals ---------------------------------------------------------------------------

    def _wants(self, topic: str) -> bool:
        # Encoding costs more than the check: skip it when nobody would see the message.
        if self._only and topic not in self._only:
            return False
        return self._writer is not None or bool(self._sinks) or (self._opened and self._cfg.enabled)

    def _write(self, topic: str, schema_name: str, data: bytes) -> None:
        with self._lock:
            if self._in_write:
                return
            self._in_write = True
            try:
                now = self._clock.now_s()
                log_time_ns = fx.time_ns(now)
                schema = SCHEMAS[schema_name]
                for sink in self._sinks:
                    try:
                        sink.message(topic, schema, log_time_ns, data)
                    except Exception:  # a viewer must never take the recording or the daemon down
                        self._sink_errors += 1
                        if self._sink_errors == 1:
                            _log.exception("recording sink failed on %s (further failures are counted)", topic)
                if self._writer is None:
                    self._maybe_retry(now)
                if self._writer is None:
                    if self._opened and self._cfg.enabled:
                        self._dropped += 1
                    return
                try:
                    channel_id = self._channel(topic, schema)
                    self._writer.add_message(channel_id, log_time_ns, data, log_time_ns)
                    self._messages += 1
                    if now - self._last_flush_s >= self._cfg.flush_ms / 1000.0:
                        self._flush(now)
                    self._maybe_rotate(now)
                except OSError as err:
                    self._dropped += 1
                    self._fail(now, err)
            finally:
                self._in_write = False

    def _channel(self, topic: str, schema: ChannelSchema) -> int:
        assert self._writer is not None
        channel_id = self._channel_ids.get(topic)
        if channel_id is None:
            schema_id = self._schema_ids.get(schema.name)
            if schema_id is None:
                schema_id = self._writer.register_schema(schema.name, schema.encoding, schema.data)
                self._schema_ids[schema.name] = schema_id
            channel_id = self._writer.register_channel(topic, schema.message_encoding, schema_id)
            self._channel_ids[topic] = channel_id
        return channel_id

    def _start_file(self) -> None:
        self._seq += 1
        stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
        path = self._dir / f"marted-{stamp}-{self._seq:03d}.mcap"
        f = open(path, "wb")  # noqa: SIM115 - closed in _finish_file
        try:
            writer = Writer(f, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
            writer.start(profile="", library=f"marted {self._metadata['marted']['version']}")
            for name, data in self._metadata.items():
                writer.add_metadata(name, data)
            f.flush()
        except BaseException:
            f.close()
            raise
        self._file, self._writer = f, writer
        self._channel_ids, self._schema_ids = {}, {}
        now = self._clock.now_s()
        self._file_start_s = self._last_flush_s = now
        self._files.append(str(path))

    def _finish_file(self) -> None:
        writer, f = self._writer, self._file
        self._writer, self._file = None, None
        if writer is None or f is None:
            return
        try:
            writer.finish()  # type: ignore[no-untyped-call]
            f.flush()
            os.fsync(f.fileno())
        except (OSError, ValueError) as err:
            self._last_error = f"closing {self._files[-1]}: {err}"
            _log.error("recording: %s", self._last_error)
        finally:
            with contextlib.suppress(OSError, ValueError):
                self._bytes_closed += f.tell()
            f.close()

    def _flush(self, now: float) -> None:
        assert self._writer is not None
        self._writer.flush()  # type: ignore[no-untyped-call]
        self._last_flush_s = now

    def _maybe_rotate(self, now: float) -> None:
        if self._writer is None or self._file is None:
            return
        too_big = self._file.tell() >= self._cfg.rotate_mb * 1e6
        too_old = now - self._file_start_s >= self._cfg.rotate_s
        if too_big or too_old:
            try:
                self._finish_file()
                self._start_file()
            except OSError as err:
                self._fail(now, err)

    def _fail(self, now: float, err: OSError) -> None:
        self._last_error = f"{self._files[-1] if self._files else self._dir}: {err.strerror or err}"
        try:
            if self._file is not None:
                self._file.close()
        except OSError:
            pass
        self._writer, self._file = None, None
        self._retry_at_s = now + RETRY_AFTER_ERROR_S
        _log.error("recording stopped, retrying in %.0f s: %s", RETRY_AFTER_ERROR_S, self._last_error)

    def _maybe_retry(self, now: float) -> None:
        if not (self._opened and self._cfg.enabled) or now < self._retry_at_s:
            return
        try:
            self._dir.mkdir(parents=True, exist_ok=True)
            self._start_file()
        except OSError as err:
            self._fail(now, err)
