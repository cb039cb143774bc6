"""Reading a flight recording back: every message in order, with damage reported, not hidden.

The streaming reader reads a file whose writer was killed (no summary: every complete chunk
counts); a file damaged in the middle, or holding fewer messages than its summary counts, raises
:class:`~marted.io.recording_schemas.RecordingFileError` instead of replaying "OK".
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

from marted.io.recording_schemas import MCAP_MAGIC, SCHEMAS, RecordingFileError


@dataclass(frozen=True, slots=True)
class RecordedMessage:
    topic: str
    schema_name: str
    log_time_ns: int
    data: bytes

    def decode(self) -> Any:
        """The protobuf message or the JSON document."""
        schema = SCHEMAS.get(self.schema_name)
        if schema is not None and schema.message_encoding == "json":
            return json.loads(self.data)
        return _decoder(self.schema_name)(self.data)


_DECODERS: dict[str, Any] = {}


def _decoder(schema_name: str) -> Any:
    dec = _DECODERS.get(schema_name)
    if dec is None:
        from mcap.records import Schema

        schema = SCHEMAS.get(schema_name)
        if schema is None or schema.encoding != "protobuf":
            raise ValueError(f"no decoder for schema {schema_name!r}")
        dec = DecoderFactory().decoder_for("protobuf", Schema(id=1, name=schema.name, encoding="protobuf",
                                                              data=schema.data))
        _DECODERS[schema_name] = dec
    return dec


@dataclass(frozen=True, slots=True)
class Recording:
    messages: tuple[RecordedMessage, ...]
    complete: bool  # False: the file ends early (crash) and was read up to its last whole chunk
    error: str = ""

    def topic(self, name: str) -> list[RecordedMessage]:
        return [m for m in self.messages if m.topic == name]

    @property
    def topics(self) -> dict[str, str]:
        return {m.topic: m.schema_name for m in self.messages}


@dataclass
class _Tally:
    """What a read saw besides the messages, to tell a whole file from a damaged one."""

    messages: int = 0
    orphans: int = 0  # messages on a channel never declared
    expected: int | None = None  # the summary's message count (closed files only)


def iter_records(stream: BinaryIO, tally: _Tally | None = None) -> Iterator[RecordedMessage]:
    """Messages of an MCAP stream in file order (chunk CRCs checked); raises at a truncated end."""
    from mcap.records import Channel, Message, Schema, Statistics

    seen = tally if tally is not None else _Tally()
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, str]] = {}
    for record in StreamReader(stream, validate_crcs=True, record_size_limit=1 << 30).records:
        if isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Channel):
            channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
        elif isinstance(record, Statistics):
            seen.expected = record.message_count
        elif isinstance(record, Message):
            seen.messages += 1
            if record.channel_id not in channels:
                seen.orphans += 1
                continue
            topic, schema_name = channels[record.channel_id]
            yield RecordedMessage(topic, schema_name, record.log_time, bytes(record.data))


def read_recording(path: str | Path) -> Recording:
    """Every readable message of a file, whether it was closed or cut off by a crash.

    A file cut off by a crash (it fails where its bytes end) reads up to its last whole chunk,
    ``complete`` False. A file damaged before its end (a chunk failing its CRC or not decoding
    with bytes after it, any failure in a file closed with its trailing magic, fewer messages
    than its summary counts) raises :class:`RecordingFileError`: what follows the damage would
    be silently missing.
    """
    out: list[RecordedMessage] = []
    try:
        if os.path.exists(path) and not os.path.isfile(path):
            raise RecordingFileError(f"cannot read {path}: not a regular file")
        f = open(path, "rb")  # noqa: SIM115 - closed below, after the reader is done with it
    except OSError as err:
        raise RecordingFileError(f"cannot read {path}: {err.strerror or err}") from err
    with f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise RecordingFileError(f"{path} is not an MCAP file")
        f.seek(0)
        tally = _Tally()
        try:
            for m in iter_records(f, tally):
                out.append(m)
        # A file cut off by a crash ends mid-record or mid-chunk (EndOfFile, struct, zstd and lz4
        # errors share no base class): everything before that point stands.
        except Exception as err:
            reason = f"{type(err).__name__}: {' '.join(str(err).split())[:160]}"
            at, size = f.tell(), os.fstat(f.fileno()).st_size
            f.seek(max(0, size - len(MCAP_MAGIC)))
            closed = size >= 2 * len(MCAP_MAGIC) and f.read(len(MCAP_MAGIC)) == MCAP_MAGIC
            if at < size or closed:
                raise RecordingFileError(f"{path} is corrupt near byte {at} of {size} "
                                         f"({len(out)} messages read before it): {reason}") from err
            return Recording(tuple(out), complete=False, error=reason)
    # A closed file whose records were damaged into unknown kinds (skipped by MCAP readers) or
    # whose channels went missing holds fewer messages than its summary counts.
    if tally.orphans or tally.expected != tally.messages:
        raise RecordingFileError(f"{path} is corrupt: its summary counts {tally.expected} messages, "
                                 f"{tally.messages - tally.orphans} could be read")
    return Recording(tuple(out), complete=True)
