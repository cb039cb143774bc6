"""The operator link over real UDP sockets on loopback: the rover's server against the client."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import socket
import sys
import time
from pathlib import Path

import pytest

from marted.clock import LoopClock, run
from marted.config import Config
from marted.operator import protocol as p
from marted.operator.client import OperatorClient, OperatorTimeout
from marted.operator.link import OperatorLink

KEY = bytes(range(32))
WRONG_KEY = bytes(range(1, 33))


class Rover:
    """Stands in for the daemon's callback: records commands and refuses start while running."""

    def __init__(self) -> None:
        self.state = "idle"
        self.received: list[tuple[p.Command, float]] = []
        self.states_at: list[str] = []  # the state each command found

    def on_command(self, command: p.Command) -> p.Outcome:
        self.received.append((command, time.perf_counter()))
        self.states_at.append(self.state)
        if command is p.Command.ESTOP:
            self.state = "estop"
        elif self.state == "estop":
            return p.Outcome.REFUSED
        elif command is p.Command.START:
            if self.state != "idle":
                return p.Outcome.REFUSED
            self.state = "drive"
        elif command is p.Command.PAUSE:
            self.state = "paused"
        elif command is p.Command.RESUME:
            self.state = "drive"
        elif command is p.Command.ABORT:
            self.state = "aborted"
        return p.Outcome.ACCEPTED

    def telemetry(self) -> p.Telemetry:
        return p.Telemetry(mission_s=12.5, state=self.state, x_m=1.5, y_m=2.0, yaw_rad=0.3, progress=0.25,
                           loads=1, estopped=self.state == "estop")


def _config(tmp_path: Path, **operator: object) -> Config:
    return Config().with_updates(paths={"state_dir": str(tmp_path)},
                                 operator={"host": "127.0.0.1", "port": 0, **operator})


def _raw_socket() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s


async def _recv(raw: socket.socket, timeout_s: float = 0.5) -> bytes:
    data, _ = await asyncio.wait_for(asyncio.get_running_loop().sock_recvfrom(raw, 100), timeout_s)
    return data


async def _hello(raw: socket.socket, addr: tuple[str, int], nonce: int = 0x5EED) -> p.Frame:
    """Open a session by hand: the rover's CHALLENGE to a HELLO."""
    raw.sendto(p.encode_hello(KEY, nonce), addr)
    challenge = p.decode(KEY, await _recv(raw))
    assert (challenge.kind, challenge.reason, challenge.echo_session, challenge.echo) == (
        p.Kind.CHALLENGE, p.Reason.HELLO, 0, nonce)
    return challenge


async def _answer(raw: socket.socket, timeout_s: float = 0.5) -> p.Frame:
    """The next ACK or CHALLENGE (telemetry skipped)."""
    while True:
        frame = p.decode(KEY, await _recv(raw, timeout_s))
        if frame.kind is not p.Kind.TELEMETRY:
            return frame


async def test_commands_with_the_key_are_accepted(tmp_path: Path) -> None:
    rover = Rover()
    link = OperatorLink(_config(tmp_path), LoopClock(asyncio.get_running_loop()), rover.on_command,
                        rover.telemetry, key=KEY)
    async with link, OperatorClient(*link.address, KEY) as client:
        acks = [await client.send(c) for c in (p.Command.START, p.Command.PAUSE, p.Command.RESUME,
                                               p.Command.START, p.Command.ABORT, p.Command.ESTOP)]
    assert [(a.outcome, a.state) for a in acks] == [
        (p.Outcome.ACCEPTED, "drive"), (p.Outcome.ACCEPTED, "paused"), (p.Outcome.ACCEPTED, "drive"),
        (p.Outcome.REFUSED, "drive"), (p.Outcome.ACCEPTED, "aborted"), (p.Outcome.ACCEPTED, "estop")]
    assert all(a.attempts == 1 for a in acks)
    assert [a.sessions_opened for a in acks] == [1, 0, 0, 0, 0, 0]  # one HELLO, then the session
    assert [c for c, _ in rover.received] == [p.Command.START, p.Command.PAUSE, p.Command.RESUME,
                                              p.Command.START, p.Command.ABORT, p.Command.ESTOP]
    stats = link.stats()
    assert stats.accepted == 6 and stats.rejected == {}


async def test_bad_datagrams_are_rejected_and_the_link_survives(tmp_path: Path) -> None:
    rover = Rover()
    link = OperatorLink(_config(tmp_path), LoopClock(asyncio.get_running_loop()), rover.on_command,
                        rover.telemetry, key=KEY)
    async with link:
        addr = link.address
        raw = _raw_socket()
        try:
            session = (await _hello(raw, addr)).session
            good = p.encode_command(KEY, session, 1, p.Command.START)
            raw.sendto(good, addr)
            assert (await _answer(raw)).outcome is p.Outcome.ACCEPTED
            bad = {
                "unauthenticated": good[:-16] + bytes(16),
                "wrong key": p.encode_command(WRONG_KEY, session, 5, p.Command.ESTOP),
                "forged session": good[:4] + (session ^ 1).to_bytes(4, "big") + good[8:],
                "truncated": good[:20],
                "garbage": os.urandom(29),
                "empty": b"",
                "telemetry as command": p.encode_telemetry(KEY, session, 9, rover.telemetry()),
                "challenge as command": p.encode_challenge(KEY, session, 9, 0, 1, p.Reason.HELLO),
            }
            for data in bad.values():
                raw.sendto(data, addr)
            await asyncio.sleep(0.2)
            assert [c for c, _ in rover.received] == [p.Command.START]
            with pytest.raises(TimeoutError):  # nothing answered any of them
                await _recv(raw, 0.2)
        finally:
            raw.close()
        async with OperatorClient(*addr, KEY) as client:
            ack = await client.send(p.Command.PAUSE)
        assert ack.outcome is p.Outcome.ACCEPTED
        async with OperatorClient(*addr, WRONG_KEY) as impostor:
            with pytest.raises(OperatorTimeout, match=r"no answer from 127.0.0.1:\d+ to estop after 2 tries"):
                await impostor.send(p.Command.ESTOP, retries=1, timeout_s=0.2)
    rejected = link.stats().rejected
    assert rejected["bad_tag"] == 5  # unauthenticated, wrong key, forged session, the impostor's two HELLOs
    assert rejected["truncated"] == 2  # 20 bytes, empty
    assert rejected["garbage"] == 3  # random bytes, telemetry and a challenge sent to the rover
    assert "replayed" not in rejected and "unknown_session" not in rejected
    assert [c for c, _ in rover.received] == [p.Command.START, p.Command.PAUSE]


async def test_replay_within_a_session_is_refused_but_an_estop_never(tmp_path: Path) -> None:
    rover = Rover()
    link = OperatorLink(_config(tmp_path), LoopClock(asyncio.get_running_loop()), rover.on_command,
                        rover.telemetry, key=KEY)
    async with link:
        addr = link.address
        raw = _raw_socket()
        try:
            session = (await _hello(raw, addr)).session
            start = p.encode_command(KEY, session, 5, p.Command.START)
            raw.sendto(start, addr)
            assert (await _answer(raw)).outcome is p.Outcome.ACCEPTED
            for replay in (start, p.encode_command(KEY, session, 4, p.Command.ABORT)):  # equal, lower
                raw.sendto(replay, addr)
                refused = await _answer(raw)
                # A clear answer: a fresh session echoing what was refused.
                assert (refused.kind, refused.reason, refused.echo_session) == (
                    p.Kind.CHALLENGE, p.Reason.REPLAYED, session)
                assert refused.session not in (0, session)
            assert refused.echo == 4
            raw.sendto(p.encode_command(KEY, session, 6, p.Command.PAUSE), addr)  # the session goes on
            assert (await _answer(raw)).outcome is p.Outcome.ACCEPTED
            # An e-stop with a counter that is not above the last one is still obeyed.
            estop = p.encode_command(KEY, session, 2, p.Command.ESTOP)
            for _ in range(2):
                raw.sendto(estop, addr)
                ack = await _answer(raw)
                assert (ack.kind, ack.acked_counter, ack.outcome, ack.state) == (
                    p.Kind.ACK, 2, p.Outcome.ACCEPTED, "estop")
        finally:
            raw.close()
    assert [c for c, _ in rover.received] == [p.Command.START, p.Command.PAUSE, p.Command.ESTOP, p.Command.ESTOP]
    assert link.stats().rejected == {"replayed": 2}


async def test_estop_reaches_the_callback_immediately_even_behind_a_flood(tmp_path: Path) -> None:
    rover = Rover()
    rover.state = "paused"
    link = OperatorLink(_config(tmp_path), LoopClock(asyncio.get_running_loop()), rover.on_command,
                        rover.telemetry, key=KEY)
    async with link:
        raw = _raw_socket()
        try:
            session = (await _hello(raw, link.address)).session
            for _ in range(100):
                raw.sendto(os.urandom(29), link.address)
            sent_at = time.perf_counter()
            raw.sendto(p.encode_command(KEY, session, 1, p.Command.ESTOP), link.address)
            reply = await _recv(raw)
            answered_at = time.perf_counter()
        finally:
            raw.close()
    assert [c for c, _ in rover.received] == [p.Command.ESTOP]
    handed_s = rover.received[0][1] - sent_at
    # The callback ran inside datagram_received, before the ACK went out.
    assert rover.received[0][1] <= answered_at
    assert handed_s < 0.25, f"e-stop took {handed_s * 1e3:.1f} ms to reach the callback"
    ack = p.decode(KEY, reply)
    assert (ack.outcome, ack.state) == (p.Outcome.ACCEPTED, "estop")
    assert link.stats().rejected["garbage"] == 100


def _minute_of_telemetry(tmp_path: Path, period_ms: int) -> tuple[int, int, int, int]:
    """(wire bytes received by the operator, telemetry frames, skipped, bytes the link counted)
    over one virtual minute on loopback."""

    async def main() -> tuple[int, int, int, int]:
        rover = Rover()
        loop = asyncio.get_running_loop()
        link = OperatorLink(_config(tmp_path, telemetry_period_ms=period_ms), LoopClock(loop),
                            rover.on_command, rover.telemetry, key=KEY)
        received: list[bytes] = []
        first = asyncio.Event()

        class Operator(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
                received.append(data)
                first.set()

        async with link:
            transport, _ = await loop.create_datagram_endpoint(Operator, remote_addr=link.address)
            try:
                transport.sendto(p.encode_hello(KEY, 1))
                await first.wait()
                first.clear()
                session = p.decode(KEY, received[0]).session
                transport.sendto(p.encode_command(KEY, session, 1, p.Command.STATUS))
                await first.wait()
                t0 = loop.time()
                task = asyncio.create_task(link.run_telemetry())
                await asyncio.sleep(60.0 - 1e-6)
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
                assert loop.time() - t0 == pytest.approx(60.0, abs=1e-3)
                await asyncio.sleep(0)
            finally:
                transport.close()
        telemetry = [p.decode(KEY, d) for d in received if len(d) == p.FRAME_BYTES[p.Kind.TELEMETRY]]
        wire = sum(len(d) + p.WIRE_OVERHEAD_BYTES for d in received)
        stats = link.stats()
        return wire, len(telemetry), stats.telemetry_skipped, stats.bytes_sent

    loop_result: tuple[int, int, int, int] = run(main(), virtual=True)
    return loop_result


def test_telemetry_at_the_default_rate_fits_10_kB_a_minute(tmp_path: Path) -> None:
    default_ms = Config().operator.telemetry_period_ms
    wire, frames, skipped, counted = _minute_of_telemetry(tmp_path, default_ms)
    # In the half-open minute [t0, t0 + 60 s): the session's CHALLENGE, the STATUS answer (ack +
    # one telemetry frame) and one frame per period after it.
    assert frames == 60_000 // default_ms
    assert skipped == 0
    assert wire == counted <= Config().operator.budget_bytes_per_min
    assert wire == (p.FRAME_BYTES[p.Kind.CHALLENGE] + 28 + p.FRAME_BYTES[p.Kind.ACK] + 28
                    + frames * (p.FRAME_BYTES[p.Kind.TELEMETRY] + 28))


def test_a_fast_period_is_held_to_the_budget(tmp_path: Path) -> None:
    wire, frames, skipped, counted = _minute_of_telemetry(tmp_path, 100)
    assert skipped > 0 and frames + skipped == 600
    assert wire == counted <= 10_000 - 8 * (p.FRAME_BYTES[p.Kind.ACK] + 28)


async def test_frames_from_before_a_restart_are_refused_and_the_client_reopens_at_once(tmp_path: Path) -> None:
    """A captured command and a captured e-stop replayed to the restarted rover do nothing; a
    client whose session the restart ended gets its e-stop through with one extra round trip."""
    rover = Rover()
    clock = LoopClock(asyncio.get_running_loop())
    raw = _raw_socket()
    try:
        async with OperatorLink(_config(tmp_path), clock, rover.on_command, rover.telemetry, key=KEY) as link:
            port = link.address[1]
            session = (await _hello(raw, link.address)).session
            captured = [p.encode_command(KEY, session, 1, p.Command.START),
                        p.encode_command(KEY, session, 2, p.Command.ESTOP)]
            for frame in captured:
                raw.sendto(frame, link.address)
                assert (await _answer(raw)).outcome is p.Outcome.ACCEPTED
        assert [c for c, _ in rover.received] == [p.Command.START, p.Command.ESTOP]
        rover = Rover()
        config = _config(tmp_path, port=port)  # the same rover, started again
        async with OperatorLink(config, clock, rover.on_command, rover.telemetry, key=KEY) as link2:
            for frame in captured:
                raw.sendto(frame, link2.address)
                refused = await _answer(raw)
                assert (refused.kind, refused.reason, refused.echo_session) == (
                    p.Kind.CHALLENGE, p.Reason.UNKNOWN_SESSION, session)
            await asyncio.sleep(0.05)
            assert rover.received == [] and rover.state == "idle"
            assert link2.stats().rejected == {"unknown_session": 2}
    finally:
        raw.close()


def _median_ms(values_s: list[float]) -> float:
    return sorted(values_s)[len(values_s) // 2] * 1e3


async def test_estop_latency_with_one_rehandshake(tmp_path: Path) -> None:
    """The e-stop of a client whose session a rover restart ended, against one in a live session:
    each reaches the callback, the restarted case after CHALLENGE and resend (two round trips)."""
    clock = LoopClock(asyncio.get_running_loop())
    live_s: list[float] = []
    reopened_s: list[float] = []
    port = 0
    for _ in range(15):
        rover = Rover()
        async with OperatorLink(_config(tmp_path, port=port), clock, rover.on_command, rover.telemetry,
                                key=KEY) as link:
            port = link.address[1]
            async with OperatorClient(*link.address, KEY) as client:
                assert (await client.send(p.Command.STATUS)).sessions_opened == 1
                t0 = time.perf_counter()
                ack = await client.send(p.Command.ESTOP)
                live_s.append(rover.received[-1][1] - t0)
                assert (ack.attempts, ack.sessions_opened, ack.state) == (1, 0, "estop")
                old_session = client.session
                await link.stop()
                rover = Rover()
                async with OperatorLink(_config(tmp_path, port=port), clock, rover.on_command, rover.telemetry,
                                        key=KEY):
                    t0 = time.perf_counter()
                    ack = await client.send(p.Command.ESTOP)
                    reopened_s.append(rover.received[-1][1] - t0)
                assert (ack.outcome, ack.attempts, ack.sessions_opened, ack.state) == (
                    p.Outcome.ACCEPTED, 2, 1, "estop")
                assert client.session not in (0, old_session)
                assert [c for c, _ in rover.received] == [p.Command.ESTOP]
    print(f"e-stop to callback, median of {len(live_s)}: live session {_median_ms(live_s):.2f} ms, "
          f"after a restart (one re-handshake) {_median_ms(reopened_s):.2f} ms, worst {max(reopened_s) * 1e3:.2f} ms")
    # Loopback on a shared machine: the bound is the client's first timeout (no try timed out).
    assert max(reopened_s) < 0.25


async def test_key_file_rules_at_start(tmp_path: Path) -> None:
    rover = Rover()
    clock = LoopClock(asyncio.get_running_loop())
    config = _config(tmp_path)
    key_path = tmp_path / "operator.key"
    p.write_new_key(key_path)
    os.chmod(key_path, 0o644)
    with pytest.raises(p.KeyFileError, match=r"operator key .*operator.key: mode 0644 lets group or others in"):
        await OperatorLink(config, clock, rover.on_command, rover.telemetry).start()
    os.chmod(key_path, 0o600)
    async with OperatorLink(config, clock, rover.on_command, rover.telemetry) as link3:
        client = OperatorClient(*link3.address, p.load_key(key_path))
        async with client:
            assert (await client.send(p.Command.STATUS)).outcome is p.Outcome.ACCEPTED
    assert os.listdir(tmp_path) == ["operator.key"]  # the link keeps no state on disk


# An operator on another machine whose wall clock is ``argv[1]`` seconds off this one's: its
# time.time() is shifted before marted is imported. It sends the command named on each stdin
# line with a fresh client (so a fresh session) and prints the ACK.
SKEWED_OPERATOR = """
import asyncio, json, os, sys, time
offset_s = float(sys.argv[1])
_time, _time_ns = time.time, time.time_ns
time.time = lambda: _time() + offset_s
time.time_ns = lambda: _time_ns() + int(offset_s * 1e9)
from marted.operator import protocol as p
from marted.operator.client import OperatorClient

async def main():
    host, port, key = sys.argv[2], int(sys.argv[3]), bytes.fromhex(os.environ["OPERATOR_KEY_HEX"])
    print(json.dumps({"wall_s": time.time()}), flush=True)
    for line in sys.stdin:
        async with OperatorClient(host, port, key) as client:
            ack = await client.send(p.Command[line.strip().upper()], timeout_s=2.0)
        print(json.dumps({"outcome": ack.outcome.name.lower(), "state": ack.state, "attempts": ack.attempts,
                          "sessions_opened": ack.sessions_opened}), flush=True)

asyncio.run(main())
"""


async def _skewed_operator(offset_s: float, address: tuple[str, int], key: bytes) -> asyncio.subprocess.Process:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-c", SKEWED_OPERATOR, str(offset_s), address[0], str(address[1]),
        stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
        env={**os.environ, "OPERATOR_KEY_HEX": key.hex()})
    assert proc.stdout is not None
    first = json.loads(await asyncio.wait_for(proc.stdout.readline(), 60.0))
    assert first["wall_s"] - time.time() == pytest.approx(offset_s, abs=30.0)  # the shift took
    return proc


async def _ask(proc: asyncio.subprocess.Process, command: str) -> dict[str, object]:
    assert proc.stdin is not None and proc.stdout is not None
    proc.stdin.write(f"{command}\n".encode())
    await proc.stdin.drain()
    line = await asyncio.wait_for(proc.stdout.readline(), 30.0)
    assert line, "the operator process died"
    doc: dict[str, object] = json.loads(line)
    return doc


async def test_estop_with_the_operator_clock_an_hour_off_in_every_state(tmp_path: Path) -> None:
    rover = Rover()
    link = OperatorLink(_config(tmp_path), LoopClock(asyncio.get_running_loop()), rover.on_command,
                        rover.telemetry, key=KEY)
    async with link:
        operators = [await _skewed_operator(offset_s, link.address, KEY) for offset_s in (3600.0, -3600.0)]
        try:
            for proc in operators:
                rover.state = "idle"
                assert await _ask(proc, "start") == {"outcome": "accepted", "state": "drive", "attempts": 1,
                                                     "sessions_opened": 1}
                for state in p.STATES:
                    rover.state = state
                    ack = await _ask(proc, "estop")
                    assert ack == {"outcome": "accepted", "state": "estop", "attempts": 1, "sessions_opened": 1}, \
                        (state, ack)
        finally:
            for proc in operators:
                assert proc.stdin is not None
                proc.stdin.close()
                assert await asyncio.wait_for(proc.wait(), 30.0) == 0
    estops = [state for (command, _), state in zip(rover.received, rover.states_at, strict=True)
              if command is p.Command.ESTOP]
    assert estops == [*p.STATES, *p.STATES]  # each found the rover in the state it was sent in
    assert link.stats().rejected == {}


def _docs(capsys: pytest.CaptureFixture[str]) -> list[dict[str, object]]:
    """The JSON lines the CLI printed (unconfigured structlog also writes the link's log lines to stdout)."""
    return [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]


async def test_marted_operator_cli_against_the_link(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from marted.cli import main

    key_path = tmp_path / "op.key"
    assert await asyncio.to_thread(main, ["operator", "keygen", "--key", str(key_path)]) == 0
    assert os.stat(key_path).st_mode & 0o777 == 0o600
    capsys.readouterr()
    rover = Rover()
    config = _config(tmp_path, telemetry_period_ms=100)
    link = OperatorLink(config, LoopClock(asyncio.get_running_loop()), rover.on_command, rover.telemetry,
                        key=p.load_key(key_path))
    async with link:
        telemetry = asyncio.create_task(link.run_telemetry())
        try:
            common = ["--host", "127.0.0.1", "--port", str(link.address[1]), "--key", str(key_path)]
            assert await asyncio.to_thread(main, ["operator", "start", *common]) == 0
            assert _docs(capsys)[-1] == {"command": "start", "outcome": "accepted",
                                                           "state": "drive", "attempts": 1}
            assert await asyncio.to_thread(main, ["operator", "start", *common]) == 1  # refused: running
            assert _docs(capsys)[-1]["outcome"] == "refused"
            assert await asyncio.to_thread(main, ["operator", "watch", "--count", "3", *common]) == 0
            lines = _docs(capsys)
            assert len(lines) == 3 and all(d["state"] == "drive" and d["loads"] == 1 for d in lines)
            assert lines[0]["x_m"] == 1.5 and lines[0]["yaw_deg"] == pytest.approx(17.19, abs=0.01)
            assert await asyncio.to_thread(main, ["operator", "estop", *common]) == 0
            assert _docs(capsys)[-1]["state"] == "estop"
            assert await asyncio.to_thread(main, ["operator", "status", *common]) == 0
            assert _docs(capsys)[-1]["estopped"] is True
        finally:
            telemetry.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await telemetry
    os.chmod(key_path, 0o644)
    assert await asyncio.to_thread(main, ["operator", "status", *common]) == 2  # a bad key file is bad input
    assert "mode 0644 lets group or others in" in capsys.readouterr().err
    os.chmod(key_path, 0o600)
    # Nobody listening any more: a clear timeout, not a hang.
    assert await asyncio.to_thread(main, ["operator", "abort", "--retries", "0", "--timeout-ms", "100",
                                          *common]) == 1
    assert "no answer from 127.0.0.1" in capsys.readouterr().err


async def test_a_failing_telemetry_source_never_stops_commands(tmp_path: Path) -> None:
    rover = Rover()

    def broken() -> p.Telemetry:
        raise RuntimeError("pose not ready")

    link = OperatorLink(_config(tmp_path), LoopClock(asyncio.get_running_loop()), rover.on_command, broken, key=KEY)
    async with link, OperatorClient(*link.address, KEY) as client:
        ack = await client.send(p.Command.ESTOP)
        assert (ack.outcome, ack.state) == (p.Outcome.ACCEPTED, "other")
        assert link.send_telemetry() is False
    assert [c for c, _ in rover.received] == [p.Command.ESTOP]
    assert link.stats().telemetry_skipped >= 1
