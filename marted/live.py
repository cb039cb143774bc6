"""Optional live view: a Foxglove WebSocket server streaming the recorder's channels.

Off by default (``[live] enabled = false``) and bound to ``live.host`` (127.0.0.1 unless the
config says otherwise: the rover's radio link is metered). The server is the ``foxglove-sdk``
one (WebSocket subprotocol ``foxglove.sdk.v1``, which the Foxglove app opens with "Open
connection" -> ``ws://HOST:PORT``); it runs on the SDK's own native threads, so logging a
message from the event loop only queues it. Each message the :class:`~marted.io.recorder.Recorder`
encodes reaches :meth:`LiveServer.message` (register with ``recorder.add_sink(live)``); a
channel is advertised the first time a message arrives on its topic, with the same schema as in
the MCAP file. Messages for a slow client are dropped past the SDK's per-client backlog, never
queued without bound.
"""

from __future__ import annotations

from typing import Any

from marted.config import Config
from marted.hal import MartedError
from marted.io.recorder import ChannelSchema


class LiveError(MartedError):
    """The live view could not start."""


class LiveServer:
    BACKLOG_MESSAGES = 256

    def __init__(self, config: Config) -> None:
        self._cfg = config.live
        self._context: Any = None
        self._server: Any = None
        self._channels: dict[str, Any] = {}

    def start(self) -> None:
        import foxglove

        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(
                name="marted", host=self._cfg.host, port=self._cfg.port, context=self._context,
                message_backlog_size=self.BACKLOG_MESSAGES)
        except Exception as err:  # the SDK raises its own RuntimeError subclasses for bind failures
            self._context = None
            raise LiveError(f"cannot start the live view on {self._cfg.host}:{self._cfg.port}: {err}") from err

    def stop(self) -> None:
        if self._server is not None:
            self._server.stop()
            self._server = None
        for channel in self._channels.values():
            channel.close()
        self._channels.clear()
        self._context = None

    def __enter__(self) -> LiveServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def port(self) -> int:
        if self._server is None:
            raise LiveError("the live view is not running")
        return int(self._server.port)

    def message(self, topic: str, schema: ChannelSchema, log_time_ns: int, data: bytes) -> None:
        if self._context is None:
            return
        channel = self._channels.get(topic)
        if channel is None:
            import foxglove

            channel = foxglove.Channel(
                topic, schema=foxglove.Schema(name=schema.name, encoding=schema.encoding, data=schema.data),
                message_encoding=schema.message_encoding, context=self._context)
            self._channels[topic] = channel
        channel.log(data, log_time=log_time_ns)
