"""The daemon as a service with the operator link: the command center starts, pauses, resumes
and e-stops a run over authenticated UDP, and watches telemetry."""

from __future__ import annotations

import asyncio
from pathlib import Path

from marted.config import load
from marted.operator import protocol as p
from marted.operator.client import OperatorClient
from marted.operator.link import OperatorLink
from marted.sdnotify import Notifier
from marted.service import serve


async def test_operator_starts_pauses_resumes_and_estops_a_run(tmp_path: Path) -> None:
    state = tmp_path / "state"
    state.mkdir()
    key_path = state / "operator.key"
    p.write_new_key(str(key_path))
    config = load("configs/sim.toml").with_updates(
        paths={"state_dir": str(state)},
        operator={"enabled": True, "host": "127.0.0.1", "port": 0, "telemetry_period_ms": 200},
        recording={"enabled": False},
        mission={"duration_s": 120.0},
    )
    stop = asyncio.Event()
    ready: asyncio.Future[object] = asyncio.get_running_loop().create_future()
    daemon_task = asyncio.create_task(serve(config, notifier=Notifier({}), stop=stop,
                                            on_ready=lambda _d, link: ready.set_result(link)))
    try:
        link: OperatorLink = await asyncio.wait_for(ready, 60.0)  # type: ignore[assignment]
        host, port = link.address
        key = p.load_key(str(key_path))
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
            assert (await client.send(p.Command.PAUSE)).outcome == p.Outcome.ACCEPTED
            t = await asyncio.wait_for(anext(frames), 5.0)
            assert t.paused
            assert (await client.send(p.Command.RESUME)).outcome == p.Outcome.ACCEPTED
            assert (await client.send(p.Command.ESTOP)).outcome == p.Outcome.ACCEPTED
            for _ in range(20):
                t = await asyncio.wait_for(anext(frames), 5.0)
                if t.estopped:
                    break
            assert t.estopped
            assert (await client.send(p.Command.RESUME)).outcome == p.Outcome.REFUSED  # e-stop is final
        # A client with the wrong key is not heard at all.
        async with OperatorClient(host, port, b"x" * 32) as intruder:
            try:
                await intruder.send(p.Command.START, retries=0, timeout_s=0.3)
                raise AssertionError("a wrong key was accepted")
            except p.OperatorError:
                pass
        assert sum(link.stats().rejected.values()) >= 1
    finally:
        stop.set()
        assert await asyncio.wait_for(daemon_task, 30.0) == 0
