"""The service's safety rules: no READY without the configured e-stop link, no WATCHDOG for a dead
mission (and a non-zero exit, so systemd restarts the daemon), a stop during start-up at once,
the link-lost reaction, and an authenticated e-stop that is never refused."""

from __future__ import annotations

import asyncio
import socket
import time
from pathlib import Path
from typing import Any

import pytest

from marted.config import Config, load
from marted.operator import protocol as p
from marted.operator.client import OperatorClient
from marted.sdnotify import Notifier
from marted.service import serve


class RecordingNotifier(Notifier):
    """sd_notify messages kept in order, with the loop time each was sent at."""

    def __init__(self) -> None:
        super().__init__({"NOTIFY_SOCKET": "/nonexistent", "WATCHDOG_USEC": "500000"})
        self.messages: list[tuple[float, str]] = []

    def _send(self, message: str) -> bool:
        self.messages.append((time.monotonic(), message))
        return True

    def sent(self, prefix: str) -> list[float]:
        return [t for t, m in self.messages if m.startswith(prefix)]


def _config(tmp_path: Path, **updates: Any) -> Config:
    state = tmp_path / "state"
    state.mkdir(exist_ok=True)
    return load("configs/sim.toml").with_updates(paths={"state_dir": str(state)}, recording={"enabled": False},
                                                 **updates)


def _operator(tmp_path: Path, **operator: Any) -> Config:
    return _config(tmp_path, operator={"enabled": True, "host": "127.0.0.1", "port": 0,
                                       "telemetry_period_ms": 200, **operator})


async def test_a_killed_mission_stops_the_watchdog_and_exits_non_zero(tmp_path: Path) -> None:
    notifier = RecordingNotifier()
    ready = asyncio.Event()
    task = asyncio.create_task(serve(_config(tmp_path), notifier=notifier, stop=asyncio.Event(),
                                     on_ready=lambda _d, _l: ready.set()))
    await asyncio.wait_for(ready.wait(), 60.0)
    mission = next(t for t in asyncio.all_tasks() if t.get_name() == "marted.mission")
    await asyncio.sleep(1.0)
    assert notifier.sent("WATCHDOG=1"), "no watchdog while the mission ran"
    killed = time.monotonic()
    mission.cancel()
    rc = await asyncio.wait_for(task, 30.0)
    assert rc == 1
    # At most the ping already on its way in the current watchdog period (250 ms) after the kill.
    late = [t for t in notifier.sent("WATCHDOG=1") if t > killed + 0.3]
    assert late == []
    status = [m for _, m in notifier.messages if m.startswith("STATUS=mission dead")]
    assert status and "mission task cancelled" in status[0]


def _key(tmp_path: Path, mode: int) -> Path:
    path = tmp_path / "state" / "operator.key"
    path.parent.mkdir(exist_ok=True)
    p.write_new_key(str(path))
    path.chmod(mode)
    return path


@pytest.mark.parametrize("problem", ["mode_0644", "missing", "port_in_use"])
async def test_an_operator_link_that_cannot_start_means_no_ready(tmp_path: Path, problem: str,
                                                                 caplog: pytest.LogCaptureFixture) -> None:
    busy: socket.socket | None = None
    port = 0
    if problem == "mode_0644":
        _key(tmp_path, 0o644)
    elif problem == "port_in_use":
        _key(tmp_path, 0o600)
        busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        busy.bind(("127.0.0.1", 0))
        port = busy.getsockname()[1]
    notifier = RecordingNotifier()
    try:
        rc = await asyncio.wait_for(serve(_operator(tmp_path, port=port), notifier=notifier,
                                          stop=asyncio.Event()), 60.0)
    finally:
        if busy is not None:
            busy.close()
    assert rc == 1
    assert not notifier.sent("READY=1")
    assert not notifier.sent("WATCHDOG=1")
    status = [m for _, m in notifier.messages if m.startswith("STATUS=startup failed: operator link: ")]
    expected = {"mode_0644": "0644", "missing": "operator.key", "port_in_use": "cannot bind"}[problem]
    assert status and expected in status[0], notifier.messages
    assert not any(t.get_name() == "marted.mission" for t in asyncio.all_tasks())


async def test_a_stop_during_start_up_ends_it_at_once(tmp_path: Path) -> None:
    """A LIDAR that accepts the connection and never answers keeps start-up waiting; SIGTERM (the
    stop event) must not wait for it."""
    async def silent(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while await reader.read(1 << 16):  # never answers; ends when the client hangs up
            pass
        writer.close()

    server = await asyncio.start_server(silent, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    config = _config(tmp_path, backends={"lidar": "hokuyo"},
                     lidar={"host": "127.0.0.1", "port": port, "silence_timeout_ms": 20_000})
    stop = asyncio.Event()
    notifier = RecordingNotifier()
    task = asyncio.create_task(serve(config, notifier=notifier, stop=stop))
    await asyncio.sleep(1.5)
    assert not task.done()
    t0 = time.monotonic()
    stop.set()
    rc = await asyncio.wait_for(task, 10.0)
    assert time.monotonic() - t0 < 1.0
    assert rc == 0 and not notifier.sent("READY=1")
    server.close()
    await server.wait_closed()


async def _ready_with_link(tmp_path: Path, **operator: Any) -> tuple[asyncio.Task[int], asyncio.Event, Any, Any, bytes]:
    key = p.load_key(str(_key(tmp_path, 0o600)))
    stop = asyncio.Event()
    ready: asyncio.Future[tuple[Any, Any]] = asyncio.get_running_loop().create_future()
    task = asyncio.create_task(serve(_operator(tmp_path, **operator), notifier=RecordingNotifier(), stop=stop,
                                     on_ready=lambda d, link: ready.set_result((d, link))))
    daemon, link = await asyncio.wait_for(ready, 60.0)
    return task, stop, daemon, link, key


async def test_a_lost_link_pauses_the_mission_when_so_configured(tmp_path: Path) -> None:
    task, stop, daemon, link, key = await _ready_with_link(tmp_path, link_timeout_s=1.0, on_link_lost="pause")
    try:
        async with OperatorClient(*link.address, key) as client:
            assert (await client.send(p.Command.START)).outcome == p.Outcome.ACCEPTED
        # The client went away: nothing authenticated comes any more.
        for _ in range(40):
            await asyncio.sleep(0.1)
            if daemon.board.paused:
                break
        assert daemon.board.paused
        assert daemon.state_name in ("safe_stop", "zero_gyro", "idle") or daemon.steps.leg is None
    finally:
        stop.set()
        assert await asyncio.wait_for(task, 30.0) == 0


async def test_an_authenticated_estop_is_never_refused(tmp_path: Path) -> None:
    """In its session an e-stop is obeyed whatever its counter (repeated, or below the last one);
    other commands whose counter is not above the last, and frames of a session this rover never
    opened, are answered with a CHALLENGE and do nothing."""
    task, stop, daemon, link, key = await _ready_with_link(tmp_path)
    try:
        host, port = link.address
        loop = asyncio.get_running_loop()
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setblocking(False)
        sock.connect((host, port))

        async def send(frame: bytes) -> p.Frame:
            await loop.sock_sendall(sock, frame)
            while True:  # telemetry may come between: the answer is an ACK or a CHALLENGE
                answer = p.decode(key, await asyncio.wait_for(loop.sock_recv(sock, 4096), 2.0))
                if answer.kind is not p.Kind.TELEMETRY:
                    return answer

        session = (await send(p.encode_hello(key, 1))).session
        assert (await send(p.encode_command(key, session, 1000, p.Command.STATUS))).outcome == p.Outcome.ACCEPTED
        stop_frame = await send(p.encode_command(key, session, 1001, p.Command.ESTOP))
        assert stop_frame.outcome == p.Outcome.ACCEPTED and daemon.board.estopped
        for counter in (1001, 5):  # replayed, below the last
            again = await send(p.encode_command(key, session, counter, p.Command.ESTOP))
            assert (again.kind, again.outcome) == (p.Kind.ACK, p.Outcome.ACCEPTED)
        # Other commands still go through the replay check.
        refused = await send(p.encode_command(key, session, 1001, p.Command.RESUME))
        assert (refused.kind, refused.reason) == (p.Kind.CHALLENGE, p.Reason.REPLAYED)
        other = await send(p.encode_command(key, session ^ 0x5A5A, 1, p.Command.RESUME))
        assert (other.kind, other.reason) == (p.Kind.CHALLENGE, p.Reason.UNKNOWN_SESSION)
        assert link.stats().rejected == {"replayed": 1, "unknown_session": 1}
        sock.close()
    finally:
        stop.set()
        assert await asyncio.wait_for(task, 30.0) == 0
