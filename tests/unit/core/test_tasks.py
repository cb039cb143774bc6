from __future__ import annotations

import asyncio

import pytest

from marted.clock import LoopClock, run
from marted.tasks import TaskRunner, TaskSpec


def test_periodic_tasks_keep_absolute_deadlines_and_count_overruns() -> None:
    async def main() -> TaskRunner:
        loop = asyncio.get_running_loop()
        clock = LoopClock(loop)
        counts = {"fast": 0, "slow": 0}

        async def fast() -> None:
            counts["fast"] += 1

        async def slow() -> None:
            counts["slow"] += 1
            await asyncio.sleep(0.03)  # longer than its 10 ms budget, in virtual time

        runner = TaskRunner(clock, [TaskSpec("fast", 16.0, 2.0, fast), TaskSpec("slow", 100.0, 10.0, slow)])
        runner.start()
        await asyncio.sleep(10.0)
        await runner.stop()
        assert runner.healthy(clock.now_s() - 0.05)
        return runner

    runner = run(main(), virtual=True)
    fast, slow = runner.stats["fast"], runner.stats["slow"]
    assert fast.runs in (624, 625) and fast.overruns == 0 and fast.late_starts == 0
    assert slow.runs in (99, 100) and slow.overruns == slow.runs
    assert max(fast.lateness_ms) == pytest.approx(0.0, abs=1e-6)


def test_a_failing_step_marks_only_its_task_unhealthy() -> None:
    async def main() -> TaskRunner:
        clock = LoopClock(asyncio.get_running_loop())

        async def ok() -> None:
            return None

        async def broken() -> None:
            raise RuntimeError("sensor exploded")

        runner = TaskRunner(clock, [TaskSpec("ok", 10.0, 1.0, ok), TaskSpec("broken", 10.0, 1.0, broken)])
        runner.start()
        await asyncio.sleep(0.1)
        assert not runner.healthy(clock.now_s())
        await runner.stop()
        return runner

    runner = run(main(), virtual=True)
    assert runner.stats["broken"].failed == "RuntimeError: sensor exploded"
    assert runner.stats["ok"].runs >= 9


def test_duplicate_names_rejected() -> None:
    async def step() -> None:
        return None

    with pytest.raises(ValueError, match="duplicate task names"):
        TaskRunner(LoopClock(asyncio.new_event_loop()), [TaskSpec("a", 1, 1, step), TaskSpec("a", 1, 1, step)])
