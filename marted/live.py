"""Optional live view: a Foxglove WebSocket server streaming the recorder's channels.

Off by default (``[live] enabled = false``) and bound to ``live.host`` (127.0.0.1 unless the
config says otherwise: the rover's radio link is metered). One port speaks both WebSocket
subprotocols a Foxglove-protocol client may ask for:

* ``foxglove.sdk.v1`` (the current Foxglove app): relayed to the ``foxglove-sdk`` server, which
  listens on a loopback port of its own and runs on the SDK's native threads;
* ``foxglove.websocket.v1`` (Lichtblick, older Foxglove Studio): served here, per the
  ws-protocol spec (serverInfo, advertise, subscribe/unsubscribe, binary message data).

Threads, channel advertising and back-pressure: ``docs/live-view.md``.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import struct
import threading
from dataclasses import dataclass, field
from typing import Any

import structlog
from websockets.typing import Subprotocol

from marted.config import Config
from marted.errors import MartedError
from marted.io.recording_schemas import ChannelSchema

log = structlog.get_logger(__name__)

SDK_SUBPROTOCOL = "foxglove.sdk.v1"
WS_SUBPROTOCOL = "foxglove.websocket.v1"
_MESSAGE_DATA = 0x01


class LiveError(MartedError):
    """The live view could not start."""


@dataclass(eq=False)
class _Client:
    """One ``foxglove.websocket.v1`` connection: its subscriptions and its bounded send queue."""

    queue: asyncio.Queue[str | bytes]
    subs: dict[int, int] = field(default_factory=dict)  # subscription id -> channel id
    dropped: int = 0

    def send(self, frame: str | bytes) -> None:
        try:
            self.queue.put_nowait(frame)
        except asyncio.QueueFull:
            self.dropped += 1


class LiveServer:
    BACKLOG_MESSAGES = 256

    def __init__(self, config: Config) -> None:
        self._cfg = config.live
        self._context: Any = None
        self._sdk_server: Any = None
        self._sdk_channels: dict[str, Any] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._server: Any = None
        # Owned by the live thread's loop:
        self._channels: dict[str, tuple[int, ChannelSchema]] = {}
        self._clients: set[_Client] = set()

    # -- life cycle ----------------------------------------------------------------------------

    def start(self) -> None:
        try:
            import foxglove
        except ImportError:  # the live extra is missing: the websocket.v1 side still serves
            log.warning("live_view_sdk_missing", note="foxglove-sdk not installed: foxglove.websocket.v1 only")
        else:
            self._context = foxglove.Context()
            try:
                self._sdk_server = foxglove.start_server(
                    name="marted", host="127.0.0.1", port=0, context=self._context,
                    message_backlog_size=self.BACKLOG_MESSAGES)
            except Exception as err:  # the SDK raises its own RuntimeError subclasses
                self._context = None
                raise LiveError(f"cannot start the live view's SDK server: {err}") from err
        loop = asyncio.new_event_loop()
        self._loop = loop
        self._thread = threading.Thread(target=loop.run_forever, name="marted.live", daemon=True)
        self._thread.start()
        try:
            self._server = asyncio.run_coroutine_threadsafe(self._serve(), loop).result(10.0)
        except Exception as err:
            self.stop()
            raise LiveError(f"cannot start the live view on {self._cfg.host}:{self._cfg.port}: {err}") from err
        log.info("live_view", host=self._cfg.host, port=self.port, subprotocols=self._subprotocols())

    def stop(self) -> None:
        loop, self._loop = self._loop, None
        if loop is not None:
            with contextlib.suppress(Exception):
                asyncio.run_coroutine_threadsafe(self._close(), loop).result(5.0)
            loop.call_soon_threadsafe(loop.stop)
            if self._thread is not None:
                self._thread.join(5.0)
            if not loop.is_running():
                loop.close()
        self._thread = None
        if self._sdk_server is not None:
            self._sdk_server.stop()
            self._sdk_server = None
        for channel in self._sdk_channels.values():
            channel.close()
        self._sdk_channels.clear()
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
        return int(self._server.sockets[0].getsockname()[1])

    # -- messages (any thread) -------------------------------------------------------------------

    def message(self, topic: str, schema: ChannelSchema, log_time_ns: int, data: bytes) -> None:
        loop = self._loop
        if loop is None:
            return
        if self._context is not None:
            channel = self._sdk_channels.get(topic)
            if channel is None:
                import foxglove

                channel = foxglove.Channel(
                    topic, schema=foxglove.Schema(name=schema.name, encoding=schema.encoding, data=schema.data),
                    message_encoding=schema.message_encoding, context=self._context)
                self._sdk_channels[topic] = channel
            channel.log(data, log_time=log_time_ns)
        with contextlib.suppress(RuntimeError):  # the loop closed under a late message
            loop.call_soon_threadsafe(self._dispatch, topic, schema, log_time_ns, data)

    # -- the live thread -------------------------------------------------------------------------

    def _subprotocols(self) -> list[Subprotocol]:
        names = [SDK_SUBPROTOCOL, WS_SUBPROTOCOL] if self._sdk_server is not None else [WS_SUBPROTOCOL]
        return [Subprotocol(n) for n in names]

    async def _serve(self) -> Any:
        from websockets.asyncio.server import serve

        return await serve(self._handle, self._cfg.host, self._cfg.port, subprotocols=self._subprotocols(),
                           max_size=1 << 20, compression=None)

    async def _close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()

    async def _handle(self, ws: Any) -> None:
        if ws.subprotocol == SDK_SUBPROTOCOL:
            await self._relay(ws)
        else:
            await self._serve_v1(ws)

    async def _relay(self, ws: Any) -> None:
        """A ``foxglove.sdk.v1`` client, frame for frame to the SDK's server and back."""
        from websockets.asyncio.client import connect
        from websockets.exceptions import ConnectionClosed

        async with connect(f"ws://127.0.0.1:{self._sdk_server.port}", subprotocols=[Subprotocol(SDK_SUBPROTOCOL)],
                           max_size=None, compression=None) as upstream:
            async def pump(src: Any, dst: Any) -> None:
                with contextlib.suppress(ConnectionClosed):
                    async for frame in src:
                        await dst.send(frame)

            # Toward the client through a bounded queue: a slow client loses message data here
            # rather than holding up the SDK's sender (which would drop the client altogether).
            queue: asyncio.Queue[str | bytes] = asyncio.Queue(self.BACKLOG_MESSAGES)

            async def receive() -> None:
                with contextlib.suppress(ConnectionClosed):
                    async for frame in upstream:
                        if isinstance(frame, str):
                            await queue.put(frame)  # control messages are never dropped
                        elif not queue.full():
                            queue.put_nowait(frame)

            async def deliver() -> None:
                with contextlib.suppress(ConnectionClosed):
                    while True:
                        await ws.send(await queue.get())

            tasks = [asyncio.ensure_future(pump(ws, upstream)), asyncio.ensure_future(receive()),
                     asyncio.ensure_future(deliver())]
            try:
                await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for task in tasks:
                    task.cancel()
                await asyncio.gather(*tasks, return_exceptions=True)

    def _advertisement(self, channel_id: int, topic: str, schema: ChannelSchema) -> dict[str, Any]:
        binary = schema.encoding in ("protobuf", "flatbuffer")
        return {"id": channel_id, "topic": topic, "encoding": schema.message_encoding, "schemaName": schema.name,
                "schema": base64.b64encode(schema.data).decode() if binary else schema.data.decode(),
                "schemaEncoding": schema.encoding}

    def _dispatch(self, topic: str, schema: ChannelSchema, log_time_ns: int, data: bytes) -> None:
        known = self._channels.get(topic)
        if known is None:
            known = (len(self._channels) + 1, schema)
            self._channels[topic] = known
            adv = json.dumps({"op": "advertise", "channels": [self._advertisement(known[0], topic, schema)]})
            for client in self._clients:
                client.send(adv)
        channel_id = known[0]
        for client in self._clients:
            for sub_id, ch in client.subs.items():
                if ch == channel_id:
                    client.send(struct.pack("<BIQ", _MESSAGE_DATA, sub_id, log_time_ns) + data)

    async def _serve_v1(self, ws: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        client = _Client(asyncio.Queue(self.BACKLOG_MESSAGES))
        await ws.send(json.dumps({"op": "serverInfo", "name": "marted", "capabilities": [],
                                  "supportedEncodings": [], "metadata": {}}))
        if self._channels:
            await ws.send(json.dumps({"op": "advertise", "channels": [
                self._advertisement(cid, topic, schema) for topic, (cid, schema) in self._channels.items()]}))
        self._clients.add(client)

        async def writer() -> None:
            while True:
                await ws.send(await client.queue.get())

        send_task = asyncio.ensure_future(writer())
        try:
            async for frame in ws:
                if isinstance(frame, str):
                    await self._on_request(ws, client, frame)
        except ConnectionClosed:
            pass
        finally:
            self._clients.discard(client)
            send_task.cancel()
            with contextlib.suppress(asyncio.CancelledError, ConnectionClosed):
                await send_task

    async def _on_request(self, ws: Any, client: _Client, frame: str) -> None:
        try:
            doc = json.loads(frame)
            op = doc["op"]
            if op == "subscribe":
                ids = {cid for cid, _ in self._channels.values()}
                for sub in doc["subscriptions"]:
                    if int(sub["channelId"]) in ids:
                        client.subs[int(sub["id"])] = int(sub["channelId"])
                    else:
                        await self._status(ws, 2, f"no channel {sub['channelId']}")
            elif op == "unsubscribe":
                for sub_id in doc["subscriptionIds"]:
                    client.subs.pop(int(sub_id), None)
            else:
                await self._status(ws, 1, f"unsupported operation {op!r}")
        except (ValueError, KeyError, TypeError) as err:
            await self._status(ws, 2, f"malformed request: {err}")

    @staticmethod
    async def _status(ws: Any, level: int, message: str) -> None:
        await ws.send(json.dumps({"op": "status", "level": level, "message": message}))
