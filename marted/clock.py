"""Time for everything in marted comes from an injected clock.

Task and algorithm code never calls ``time.monotonic()``: it asks a :class:`Clock`. On the rover
the clock is the event loop's monotonic time. In the simulator the event loop itself runs on
virtual time (:class:`VirtualTimeLoop`): whenever every coroutine is waiting on a timer and no
socket or executor job is pending, the loop jumps straight to the next timer instead of
sleeping, so a 10-minute mission runs in seconds of wall time and every ``asyncio.sleep`` keeps
its meaning. ``run(..., stall_wall_s=...)`` watches it from a thread: virtual time standing still
for that long in wall time (a computation holding it, a wait on real I/O that never comes, a
spin) ends the run with :class:`VirtualTimeStalled` and what the loop was doing.
"""

from __future__ import annotations

import asyncio
import contextlib
import selectors
import sys
import threading
import time
from collections.abc import Awaitable, Iterator
from typing import Protocol, TypeVar, runtime_checkable

T = TypeVar("T")


class VirtualTimeStalled(RuntimeError):
    """Virtual time stood still for ``stalled_wall_s`` of wall time at ``virtual_s``."""

    def __init__(self, virtual_s: float, stalled_wall_s: float, reason: str) -> None:
        self.virtual_s = virtual_s
        self.stalled_wall_s = stalled_wall_s
        self.reason = reason
        super().__init__(f"virtual time stood still at {virtual_s:.3f} s for {stalled_wall_s:.0f} s of wall "
                         f"time: {reason}")


@runtime_checkable
class Clock(Protocol):
    """Monotonic seconds, shared by the daemon and the simulator."""

    def now_s(self) -> float: ...


class MonotonicClock:
    """Host monotonic time, for code that runs outside an event loop (CLI tools, benches)."""

    def now_s(self) -> float:
        return time.monotonic()


class ManualClock:
    """A clock that moves only when told to: for pure unit tests."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t_s = start_s

    def now_s(self) -> float:
        return self._t_s

    def advance(self, dt_s: float) -> None:
        if dt_s < 0:
            raise ValueError(f"time cannot go backwards (dt_s={dt_s})")
        self._t_s += dt_s

    def set(self, t_s: float) -> None:
        if t_s < self._t_s:
            raise ValueError(f"time cannot go backwards ({t_s} < {self._t_s})")
        self._t_s = t_s


class LoopClock:
    """The running event loop's time: real on the rover, virtual in the simulator."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def now_s(self) -> float:
        return self._loop.time()


class _FastForwardSelector(selectors.BaseSelector):
    """Wraps the real selector: polls real I/O without blocking, then advances virtual time.

    Real file descriptors (loopback sockets of the emulators, the loop's self-pipe) are always
    polled first, so real protocol traffic is never starved. While a job holds the clock
    (:meth:`VirtualTimeLoop.hold`, e.g. planning in an executor thread) the selector blocks on real
    I/O instead, so virtual time does not run ahead of a computation and results stay
    deterministic.
    """

    def __init__(self, inner: selectors.BaseSelector, loop: VirtualTimeLoop) -> None:
        self._inner = inner
        self._loop = loop

    def register(self, fileobj, events, data=None):  # type: ignore[no-untyped-def]
        return self._inner.register(fileobj, events, data)

    def unregister(self, fileobj):  # type: ignore[no-untyped-def]
        return self._inner.unregister(fileobj)

    def modify(self, fileobj, events, data=None):  # type: ignore[no-untyped-def]
        return self._inner.modify(fileobj, events, data)

    def get_map(self):  # type: ignore[no-untyped-def]
        return self._inner.get_map()

    def close(self) -> None:
        self._inner.close()

    def select(self, timeout=None):  # type: ignore[no-untyped-def]
        ready = self._inner.select(0)
        if ready or timeout == 0:
            return ready
        if self._loop.held:
            # A computation owns time: wait for it (its completion wakes the self-pipe).
            # (bounded, so a hold taken by mistake on the loop thread cannot hang forever).
            return self._inner.select(0.5)
        if timeout is None:
            # Nothing scheduled at all: only real I/O can wake us.
            return self._inner.select(None)
        if self._loop.real_io_grace_s > 0.0:
            # Give peers in other threads or processes a moment of real time before jumping.
            ready = self._inner.select(self._loop.real_io_grace_s)
            if ready:
                return ready
        self._loop.advance(timeout)
        return []


class VirtualTimeLoop(asyncio.SelectorEventLoop):
    """An asyncio loop whose ``time()`` is virtual and fast-forwards over idle waits."""

    def __init__(self, start_s: float = 0.0, real_io_grace_s: float = 0.0) -> None:
        super().__init__(selectors.DefaultSelector())
        self._virtual_s = start_s
        self._holds = 0
        self._hold_lock = threading.Lock()
        self.real_io_grace_s = real_io_grace_s
        self._selector = _FastForwardSelector(self._selector, self)  # type: ignore[has-type]

    def time(self) -> float:
        return self._virtual_s

    def advance(self, dt_s: float) -> None:
        if dt_s > 0:
            self._virtual_s += dt_s

    def stall_reason(self) -> str:
        """What keeps virtual time from moving (read from the watchdog thread: a best guess)."""
        if self.held:
            return "a computation holds the clock and has not finished"
        if self._ready:  # type: ignore[attr-defined]
            return "callbacks are ready on every turn (a task spins without waiting on time)"
        if not self._scheduled:  # type: ignore[attr-defined]
            return "no timer is scheduled: every task waits on real I/O that does not come"
        return "the loop thread is blocked (a long call inside the event loop)"

    def _run_once(self) -> None:
        # asyncio runs a timer due within the clock resolution (1 ns) of now as if due now, while
        # time stays before it: a coroutine that then checks ``now >= deadline`` sleeps again
        # for that nanosecond, and without a real wait time never moves (a spin at full CPU).
        # Virtual time therefore moves to such a timer first: every timer fires at or after its
        # own time.
        # Whether or not other callbacks are ready: with real I/O ready on every turn (a stream
        # from an emulator) time would otherwise stay a few ulps short of such a timer for good.
        scheduled = self._scheduled  # type: ignore[attr-defined]
        if scheduled:
            when = scheduled[0].when()
            if self._virtual_s < when <= self._virtual_s + self._clock_resolution:  # type: ignore[attr-defined]
                self._virtual_s = when
        super()._run_once()  # type: ignore[misc]

    @property
    def held(self) -> bool:
        return self._holds > 0

    @contextlib.contextmanager
    def hold(self) -> Iterator[None]:
        """Freeze virtual time while a computation (often in a thread) runs."""
        with self._hold_lock:
            self._holds += 1
        try:
            yield
        finally:
            with self._hold_lock:
                self._holds -= 1
            self.call_soon_threadsafe(lambda: None)


@contextlib.contextmanager
def hold_time(loop: asyncio.AbstractEventLoop) -> Iterator[None]:
    """Hold virtual time if ``loop`` is virtual; a no-op on a real loop."""
    if isinstance(loop, VirtualTimeLoop):
        with loop.hold():
            yield
    else:
        yield


async def within(aw: Awaitable[T], timeout_s: float) -> T:
    """``await aw``, raising TimeoutError after ``timeout_s``.

    Unlike Python 3.11's ``asyncio.wait_for`` (which runs ``aw`` as a task of its own and drops a
    cancellation that arrives as that task completes, leaving the caller running on after a
    stop), ``aw`` runs in the caller's task under ``asyncio.timeout``: a cancel is never lost.
    """
    async with asyncio.timeout(timeout_s):
        return await aw


async def sleep_until(clock: Clock, deadline_s: float) -> None:
    """Sleep to an absolute deadline (``next += period`` scheduling never accumulates drift)."""
    delay_s = deadline_s - clock.now_s()
    await asyncio.sleep(max(0.0, delay_s))


REALTIME_SWITCH_INTERVAL_S = 0.0005


class _StallWatchdog:
    """A thread that cancels the run when virtual time has not moved for ``stall_wall_s``."""

    def __init__(self, loop: VirtualTimeLoop, task: asyncio.Future[object], stall_wall_s: float) -> None:
        self._loop = loop
        self._task = task
        self.stall_wall_s = stall_wall_s
        self.stalled: VirtualTimeStalled | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._watch, name="virtual-time-watchdog", daemon=True)

    def __enter__(self) -> _StallWatchdog:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    def _watch(self) -> None:
        loop = self._loop
        last_s, since = loop.time(), time.monotonic()
        poll_s = min(1.0, self.stall_wall_s / 4.0)
        while not self._stop.wait(poll_s):
            now_s = loop.time()
            if now_s != last_s:
                last_s, since = now_s, time.monotonic()
                continue
            if time.monotonic() - since < self.stall_wall_s:
                continue
            if self.stalled is None:
                self.stalled = VirtualTimeStalled(now_s, time.monotonic() - since, loop.stall_reason())
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(self._task.cancel, str(self.stalled))
            else:
                with contextlib.suppress(RuntimeError):  # the cancel was swallowed: stop the loop
                    loop.call_soon_threadsafe(loop.stop)
            since = time.monotonic()


def run(coro, *, virtual: bool, start_s: float = 0.0, real_io_grace_s: float = 0.0,  # type: ignore[no-untyped-def]
        stall_wall_s: float | None = None):
    """Run ``coro`` to completion on a virtual-time or a real-time loop.

    ``real_io_grace_s``: before each virtual jump, how long to wait for real I/O from peers in
    other threads (driver reader threads); 0 when everything lives on the loop.
    ``stall_wall_s`` (virtual only): raise :class:`VirtualTimeStalled` when virtual time has not
    moved for that long in wall time, instead of hanging.
    """
    if stall_wall_s is not None and not stall_wall_s > 0.0:
        coro.close()
        raise ValueError(f"stall_wall_s must be positive (got {stall_wall_s})")
    # On the wall clock: select(2) takes its timeout in microseconds, epoll(7) (the default) in
    # whole milliseconds rounded up, which would wake every timed task up to 1 ms late. The
    # daemon watches a handful of descriptors, far below select's limit.
    loop: asyncio.AbstractEventLoop = (VirtualTimeLoop(start_s, real_io_grace_s) if virtual
                                       else asyncio.SelectorEventLoop(selectors.SelectSelector()))
    switch_s = sys.getswitchinterval()
    if not virtual:
        # The loop thread shares the GIL with the executor's workers (detection, planning): a
        # worker in pure Python keeps it for a whole switch interval (5 ms by default) before
        # the 16 ms task's wake-up gets it back. A shorter interval bounds that wait.
        sys.setswitchinterval(REALTIME_SWITCH_INTERVAL_S)
    try:
        if not (virtual and stall_wall_s is not None):
            return loop.run_until_complete(coro)
        assert isinstance(loop, VirtualTimeLoop)
        task = loop.create_task(coro)
        with _StallWatchdog(loop, task, stall_wall_s) as watchdog:
            try:
                return loop.run_until_complete(task)
            except (asyncio.CancelledError, RuntimeError) as err:
                if watchdog.stalled is not None:
                    raise watchdog.stalled from err
                raise
    finally:
        try:
            loop.run_until_complete(loop.shutdown_asyncgens())
            loop.run_until_complete(loop.shutdown_default_executor())
        finally:
            loop.close()
            sys.setswitchinterval(switch_s)
