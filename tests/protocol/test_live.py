"""The live view over a real WebSocket: a Foxglove-protocol client subscribes and decodes."""

from __future__ import annotations

import asyncio
import json
import socket
import struct

import numpy as np
import pytest
import websockets
from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

from marted.clock import ManualClock
from marted.config import Config
from marted.io.recorder import Recorder
from marted.live import LiveError, LiveServer
from marted.messages import DriveCommand, LidarScan, Pose2D

SUBPROTOCOL = "foxglove.sdk.v1"


def _config() -> Config:
    return Config().with_updates(live={"enabled": True, "host": "127.0.0.1", "port": 0},
                                 recording={"enabled": False})


async def _json_op(ws: websockets.ClientConnection, op: str) -> dict[str, object]:
    while True:
        msg = await asyncio.wait_for(ws.recv(), 5.0)
        if isinstance(msg, str):
            doc = json.loads(msg)
            if doc.get("op") == op:
                return doc  # type: ignore[no-any-return]


async def test_live_view_streams_recorder_channels() -> None:
    clock = ManualClock(50.0)
    live = LiveServer(_config())
    rec = Recorder(_config(), clock)
    rec.add_sink(live)
    with live:
        rec.pose(Pose2D(t_s=50.0, x_m=1.0, y_m=2.0, yaw_rad=0.5))  # advertises /pose before anyone connects
        async with websockets.connect(f"ws://127.0.0.1:{live.port}", subprotocols=[SUBPROTOCOL]) as ws:
            info = await _json_op(ws, "serverInfo")
            assert info["name"] == "marted"
            adv = await _json_op(ws, "advertise")
            channels = {c["topic"]: c for c in adv["channels"]}  # type: ignore[union-attr, index]
            assert channels["/pose"]["schemaName"] == "foxglove.PoseInFrame"
            assert channels["/pose"]["encoding"] == "protobuf"
            ranges = np.linspace(1.0, 2.0, 1081)
            rec.scan(LidarScan(t_s=50.0, device_t_ms=0, first_step=0, angle_min_rad=-2.356,
                               angle_increment_rad=0.00436, ranges_m=ranges, codes=np.zeros(1081, np.uint8)))
            adv2 = await _json_op(ws, "advertise")
            scan_ch = adv2["channels"][0]  # type: ignore[index]
            assert (scan_ch["topic"], scan_ch["schemaName"]) == ("/scan", "foxglove.LaserScan")
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": channels["/pose"]["id"]}, {"id": 2, "channelId": scan_ch["id"]}]}))
            await asyncio.sleep(0.2)  # the subscription reaches the server's threads
            clock.advance(0.1)
            rec.scan(LidarScan(t_s=50.1, device_t_ms=25, first_step=0, angle_min_rad=-2.356,
                               angle_increment_rad=0.00436, ranges_m=ranges, codes=np.zeros(1081, np.uint8)))
            rec.pose(Pose2D(t_s=50.1, x_m=1.5, y_m=2.5, yaw_rad=0.75))
            rec.drive(DriveCommand(t_s=50.1, left_m_s=0.1, right_m_s=0.1))  # not subscribed: not sent
            got: dict[int, tuple[int, bytes]] = {}
            while len(got) < 2:
                msg = await asyncio.wait_for(ws.recv(), 5.0)
                if isinstance(msg, bytes) and msg[0] == 0x01:  # message data
                    sub_id, log_time_ns = struct.unpack_from("<IQ", msg, 1)
                    got[sub_id] = (log_time_ns, msg[13:])
            with pytest.raises(TimeoutError):
                while True:
                    msg = await asyncio.wait_for(ws.recv(), 0.3)
                    assert not (isinstance(msg, bytes) and msg[0] == 0x01), "unsubscribed channel streamed"
    assert got[1][0] == got[2][0] == 50_100_000_000
    pose = PoseInFrame.FromString(got[1][1])
    assert (pose.pose.position.x, pose.pose.position.y) == (1.5, 2.5)
    scan = LaserScan.FromString(got[2][1])
    assert np.allclose(scan.ranges, ranges)


def test_live_view_bind_failure_is_a_clear_error() -> None:
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen()
    try:
        port = blocker.getsockname()[1]
        config = Config().with_updates(live={"enabled": True, "port": port})
        with pytest.raises(LiveError, match=rf"cannot start the live view on 127.0.0.1:{port}"):
            LiveServer(config).start()
    finally:
        blocker.close()
    with pytest.raises(LiveError, match="not running"):
        _ = LiveServer(Config()).port
