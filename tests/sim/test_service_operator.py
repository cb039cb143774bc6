"""The daemon as a service with the operator link: the command center starts, pauses, resumes
and e-stops a run over authenticated UDP and watches telemetry; operators whose wall clocks are
an hour off are obeyed, and frames captured before the service restarted are not."""

from __future__ import annotations

import asyncio
import json
import socket
import sys
import time
from pathlib import Path
from typing import Any

from marted.config import Config, load
from marted.operator import protocol as p
from marted.operator.client import OperatorClient
from marted.operator.link import OperatorLink
from marted.sdnotify import Notifier
from marted.service import serve

# ``marted operator`` on a machine whose wall clock is argv[1] seconds off: time.time() is shifted
# before marted is imported.
SKEWED_CLI = """
import sys, time
offset_s = float(sys.argv[1])
_time, _time_ns = time.time, time.time_ns
time.time = lambda: _time() + offset_s
time.time_ns = lambda: _time_ns() + int(offset_s * 1e9)
from marted.cli import main
sys.exit(main(sys.argv[2:]))
"""


async def _skewed_cli(offset_s: float, *argv: str) -> tuple[int, dict[str, Any]]:
    proc = await asyncio.create_subprocess_exec(sys.executable, "-c", SKEWED_CLI, str(offset_s), *argv,
                                                stdout=asyncio.subprocess.PIPE)
    out, _ = await asyncio.wait_for(proc.communicate(), 120.0)
    docs = [json.loads(line) for line in out.decode().splitlines() if line.startswith('{"command"')]
    assert len(docs) == 1, out
    return await proc.wait(), docs[0]


def _config(state: Path, port: int = 0) -> Config:
    return load("configs/sim.toml").with_updates(
        paths={"state_dir": str(state)},
        operator={"enabled": True, "host": "127.0.0.1", "port": port, "telemetry_period_ms": 200},
        recording={"enabled": False},
        mission={"duration_s": 120.0},
    )


async def _serve(config: Config) -> tuple[asyncio.Task[int], asyncio.Event, Any, OperatorLink]:
    stop = asyncio.Event()
    ready: asyncio.Future[tuple[Any, OperatorLink]] = asyncio.get_running_loop().create_future()
    task = asyncio.create_task(serve(config, notifier=Notifier({}), stop=stop,
                                     on_ready=lambda d, link: ready.set_result((d, link))))
    # The first start compiles the kernels: slow on a loaded machine.
    daemon, link = await asyncio.wait_for(ready, 300.0)
    return task, stop, daemon, link


async def _raw_command(sock: socket.socket, key: bytes, frame: bytes) -> p.Frame:
    """Send one frame; the rover's next ACK or CHALLENGE (telemetry skipped)."""
    loop = asyncio.get_running_loop()
    await loop.sock_sendall(sock, frame)
    while True:
        answer = p.decode(key, await asyncio.wait_for(loop.sock_recv(sock, 4096), 5.0))
        if answer.kind is not p.Kind.TELEMETRY:
            return answer


async def test_operator_starts_pauses_resumes_and_estops_a_run(tmp_path: Path) -> None:
    state = tmp_path / "state"
    state.mkdir()
    key_path = state / "operator.key"
    p.write_new_key(str(key_path))
    key = p.load_key(str(key_path))
    task, stop, daemon, link = await _serve(_config(state))
    try:
        host, port = link.address
        cli = ["operator", "--host", host, "--port", str(port), "--key", str(key_path)]
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.setblocking(False)
        raw.connect((host, port))
        async with OperatorClient(host, port, key) as client:
            assert (await client.send(p.Command.STATUS)).outcome == p.Outcome.ACCEPTED
            frames = client.telemetry()
            first = await asyncio.wait_for(anext(frames), 5.0)
            assert first.state == "idle" and not first.estopped
            # Without START the mission does not run when an operator link is configured.
            assert (await client.send(p.Command.START)).outcome == p.Outcome.ACCEPTED
            assert (await client.send(p.Command.START)).outcome == p.Outcome.REFUSED  # already running
            seen: set[str] = set()
            for _ in range(100):
                t = await asyncio.wait_for(anext(frames), 5.0)
                seen.add(t.state)
                if t.state not in ("idle", "zero_gyro"):
                    break
            assert "zero_gyro" in seen or "localize" in seen
            # What an eavesdropper captures: a session's HELLO, a START and an e-stop.
            session = (await _raw_command(raw, key, p.encode_hello(key, 77))).session
            captured = [p.encode_command(key, session, 1, p.Command.START),
                        p.encode_command(key, session, 2, p.Command.PAUSE)]
            assert (await _raw_command(raw, key, captured[0])).outcome == p.Outcome.REFUSED  # running
            assert (await _raw_command(raw, key, captured[1])).outcome == p.Outcome.ACCEPTED
            # Telemetry follows the last command's sender: STATUS brings it back to this client.
            assert (await client.send(p.Command.STATUS)).outcome == p.Outcome.ACCEPTED
            t = await asyncio.wait_for(anext(frames), 5.0)
            assert t.paused
            # An operator whose clock is an hour ahead resumes the run.
            rc, doc = await _skewed_cli(3600.0, *cli, "resume")
            assert (rc, doc["outcome"]) == (0, "accepted") and not daemon.board.paused
            # One an hour behind e-stops it.
            running_state = daemon.state_name
            rc, doc = await _skewed_cli(-3600.0, *cli, "estop")
            assert (rc, doc["outcome"]) == (0, "accepted") and daemon.board.estopped, running_state
            captured.append(p.encode_command(key, session, 3, p.Command.ESTOP))
            assert (await _raw_command(raw, key, captured[2])).outcome == p.Outcome.ACCEPTED
            assert (await client.send(p.Command.STATUS)).outcome == p.Outcome.ACCEPTED
            for _ in range(20):
                t = await asyncio.wait_for(anext(frames), 5.0)
                if t.estopped:
                    break
            assert t.estopped
            assert (await client.send(p.Command.RESUME)).outcome == p.Outcome.REFUSED  # e-stop is final
            await frames.aclose()
        # A client with the wrong key is not heard at all.
        async with OperatorClient(host, port, b"x" * 32) as intruder:
            try:
                await intruder.send(p.Command.START, retries=0, timeout_s=0.3)
                raise AssertionError("a wrong key was accepted")
            except p.OperatorError:
                pass
        assert link.stats().rejected.get("bad_tag", 0) >= 1
    finally:
        stop.set()
        assert await asyncio.wait_for(task, 30.0) == 0

    # The service starts again on the same port: the captured frames are from a session it never
    # opened. Each is answered with a CHALLENGE and does nothing.
    task, stop, daemon, link = await _serve(_config(state, port=port))
    try:
        for frame in captured:
            answer = await _raw_command(raw, key, frame)
            assert (answer.kind, answer.reason, answer.echo_session) == (
                p.Kind.CHALLENGE, p.Reason.UNKNOWN_SESSION, session)
        await asyncio.sleep(0.3)
        assert not daemon.board.estopped and not daemon.board.paused and daemon.state_name == "idle"
        assert link.stats().rejected == {"unknown_session": 3}
        # The operator's own client simply opens a session and is obeyed.
        t0 = time.perf_counter()
        rc, doc = await _skewed_cli(-3600.0, "operator", "--host", host, "--port", str(port), "--key",
                                    str(key_path), "estop")
        assert (rc, doc["outcome"]) == (0, "accepted") and daemon.board.estopped, time.perf_counter() - t0
    finally:
        raw.close()
        stop.set()
        assert await asyncio.wait_for(task, 30.0) == 0
