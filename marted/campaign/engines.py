"""Where a campaign's missions run: local worker processes, this process, or Ray tasks.

Each engine calls ``on_result`` once per mission. A worker that dies (killed, out of memory, a
lost node) has its mission retried up to ``max_attempts``; a mission over its wall-time limit
(its own ``MissionSpec.timeout_s``, else the engine's ``timeout_s``) has its worker stopped and
is recorded as a timeout, and its slot goes to the next mission.
Ray is imported only when asked for, so the local engine needs nothing beyond marted.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from typing import Any

from marted.campaign.mission import MissionResult, MissionSpec, run_one
from marted.campaign.runner import OnResult

ENGINES = ("local", "ray")
MAX_TIMEOUT_S = 604_800.0  # the longest --timeout-s taken (a week): more is a typo, not a limit
RAY_INSTALL_HINT = "Ray is not installed: pip install 'marted[ray]' (or bash tools/setup.sh for a developer venv)"


class EngineUnavailable(Exception):
    """The chosen engine cannot run here (Ray not installed, cluster unreachable)."""


def _limit_s(spec: MissionSpec, default_s: float | None) -> float | None:
    """The mission's wall-time limit: its own, else the engine's (None: no limit)."""
    return spec.timeout_s if spec.timeout_s is not None else default_s


def _timeout_reason(timeout_s: float) -> str:
    return f"timeout: over {timeout_s:g} s of wall time"


def _local_worker(conn: Any) -> None:
    """A worker process: missions in over its pipe, plain-data results out, until told to stop."""
    while True:
        try:
            job = conn.recv()
        except EOFError:
            return
        if job is None:
            return
        key, args = job
        out = run_one(*args)
        conn.send((key, out))


class LocalEngine:
    """Long-lived spawned worker processes, one mission each at a time, each on its own pipe."""

    name = "local"

    def __init__(self, jobs: int, timeout_s: float | None = None, max_attempts: int = 3,
                 log_level: str = "warning") -> None:
        self.jobs = max(1, jobs)
        self.timeout_s = timeout_s
        self.max_attempts = max_attempts
        self.log_level = log_level
        self.workers: dict[int, tuple[Any, Any]] = {}  # pid -> (process, parent end of its pipe)
        self._busy: dict[int, tuple[str, float]] = {}  # pid -> (mission key, started, monotonic s)

    def worker_pids(self) -> list[int]:
        return list(self.workers)

    def busy(self) -> dict[int, tuple[str, float]]:
        """Worker pid -> (mission key, time.monotonic() when it was handed over)."""
        return dict(self._busy)

    def _spawn(self) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")  # fresh interpreters: no threads or loops inherited
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_local_worker, args=(child,), daemon=True,
                           name="marted-campaign-worker")
        proc.start()
        child.close()
        assert proc.pid is not None
        self.workers[proc.pid] = (proc, parent)

    def run(self, specs: list[MissionSpec], on_result: OnResult, note: Callable[[str], None]) -> None:
        from multiprocessing.connection import wait

        pending = list(reversed(specs))
        by_key = {s.key: s for s in specs}
        attempts: dict[str, int] = {}
        self._busy = {}
        for _ in range(min(self.jobs, len(specs))):
            self._spawn()
        try:
            while pending or self._busy:
                for pid, (_, conn) in list(self.workers.items()):
                    if pid not in self._busy and pending:
                        spec = pending.pop()
                        attempts[spec.key] = attempts.get(spec.key, 0) + 1
                        conn.send((spec.key, spec.job(self.log_level)))
                        self._busy[pid] = (spec.key, time.monotonic())
                watch: dict[Any, int] = {}
                for pid, (proc, conn) in self.workers.items():
                    if pid in self._busy:
                        watch[conn] = pid
                        watch[proc.sentinel] = pid
                for pid in dict.fromkeys(watch[obj] for obj in wait(list(watch), timeout=0.5)):
                    if pid not in self._busy:
                        continue
                    key, _ = self._busy[pid]
                    spec = by_key[key]
                    got = self._receive(pid)
                    if got is not None:
                        del self._busy[pid]
                        on_result(MissionResult.from_worker(spec, got[1], attempts[key]))
                        continue
                    proc = self.workers[pid][0]
                    if proc.is_alive():
                        continue
                    del self._busy[pid]
                    self._drop(pid)
                    self._spawn()
                    reason = f"worker {pid} lost (exit code {proc.exitcode})"
                    if attempts[key] < self.max_attempts:
                        note(f"mission {key}: {reason}, retrying (attempt {attempts[key] + 1})")
                        pending.append(spec)
                    else:
                        on_result(MissionResult(key, "lost", None, reason, attempts[key], spec.params))
                self._expire(by_key, attempts, on_result)
        finally:
            for pid in list(self.workers):
                self._drop(pid, stop=True)

    def _receive(self, pid: int) -> Any:
        conn = self.workers[pid][1]
        if not conn.poll():
            return None
        try:
            return conn.recv()
        except (EOFError, OSError):
            return None

    def _expire(self, by_key: dict[str, MissionSpec], attempts: dict[str, int], on_result: OnResult) -> None:
        """Stop the workers of missions over their time and start fresh ones in their place."""
        now = time.monotonic()
        for pid, (key, started) in list(self._busy.items()):
            limit_s = _limit_s(by_key[key], self.timeout_s)
            if limit_s is not None and now - started > limit_s:
                del self._busy[pid]
                self._drop(pid, kill=True)
                self._spawn()
                on_result(MissionResult(key, "timeout", None, _timeout_reason(limit_s), attempts[key],
                                        by_key[key].params))

    def _drop(self, pid: int, kill: bool = False, stop: bool = False) -> None:
        proc, conn = self.workers.pop(pid)
        if stop:
            with contextlib.suppress(OSError):
                conn.send(None)
            proc.join(timeout=5)
        if kill or proc.is_alive():
            proc.kill()
        proc.join(timeout=5)
        conn.close()


class InProcessEngine:
    """Missions one after another in this process (``--jobs 1``): no workers to lose."""

    name = "local"

    def __init__(self, log_level: str = "warning") -> None:
        self.log_level = log_level

    def run(self, specs: list[MissionSpec], on_result: OnResult, note: Callable[[str], None]) -> None:
        del note
        if any(s.timeout_s is not None for s in specs):
            raise EngineUnavailable("a mission with a time limit needs worker processes (LocalEngine)")
        for spec in specs:
            on_result(MissionResult.from_worker(spec, run_one(*spec.job(self.log_level)), 1))


def import_ray() -> Any:
    """The ``ray`` module, or :class:`EngineUnavailable` saying how to install it."""
    try:
        import ray
    except ImportError as err:
        raise EngineUnavailable(RAY_INSTALL_HINT) from err
    return ray


class RayEngine:
    """Missions as Ray tasks: on a local Ray instance (no address) or a cluster (``address``).

    Ray retries a task whose worker died (``max_retries``); the runner keeps at most as many tasks
    in flight as the cluster has CPUs, so a task's wall-time deadline starts near its real start.
    A task over its time is force-cancelled (its worker process killed, its CPU freed).
    """

    name = "ray"

    def __init__(self, address: str | None = None, timeout_s: float | None = None, max_attempts: int = 3,
                 log_level: str = "warning", num_cpus: int | None = None) -> None:
        self.ray = import_ray()
        self.address = address
        self.timeout_s = timeout_s
        self.max_attempts = max_attempts
        self.log_level = log_level
        self.num_cpus = num_cpus

    def run(self, specs: list[MissionSpec], on_result: OnResult, note: Callable[[str], None]) -> None:
        ray = self.ray
        started_here = not ray.is_initialized()
        if started_here:
            try:
                if self.address:
                    ray.init(address=self.address, log_to_driver=False)
                else:
                    ray.init(num_cpus=self.num_cpus, log_to_driver=False, include_dashboard=False)
            except Exception as err:  # ConnectionError and Ray's own errors alike
                raise EngineUnavailable(f"cannot start or reach Ray ({self.address or 'local'}): {err}") from err
        try:
            self._run(specs, on_result)
        finally:
            if started_here:
                ray.shutdown()

    def _run(self, specs: list[MissionSpec], on_result: OnResult) -> None:
        ray = self.ray
        remote = ray.remote(num_cpus=1, max_retries=self.max_attempts - 1, retry_exceptions=False)(run_one)
        slots = max(1, int(ray.cluster_resources().get("CPU", 1)))
        pending = list(reversed(specs))
        inflight: dict[Any, tuple[MissionSpec, float]] = {}
        while pending or inflight:
            while pending and len(inflight) < slots:
                spec = pending.pop()
                ref = remote.remote(*spec.job(self.log_level))
                inflight[ref] = (spec, time.monotonic())
            ready, _ = ray.wait(list(inflight), num_returns=1, timeout=0.5)
            for ref in ready:
                spec, _ = inflight.pop(ref)
                try:
                    out = ray.get(ref)
                except Exception as err:  # a lost worker after every retry, a lost node
                    reason = f"worker lost: {type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
                    on_result(MissionResult(spec.key, "lost", None, reason, self.max_attempts, spec.params))
                    continue
                on_result(MissionResult.from_worker(spec, out, 1))
            now = time.monotonic()
            for ref, (spec, started) in list(inflight.items()):
                limit_s = _limit_s(spec, self.timeout_s)
                if limit_s is not None and now - started > limit_s:
                    del inflight[ref]
                    ray.cancel(ref, force=True)
                    on_result(MissionResult(spec.key, "timeout", None, _timeout_reason(limit_s), 1, spec.params))


def make_engine(name: str, jobs: int, address: str | None = None, timeout_s: float | None = None,
                log_level: str = "warning") -> LocalEngine | InProcessEngine | RayEngine:
    """The engine ``--engine``/``--jobs``/``--address``/``--timeout-s`` ask for."""
    if name == "ray":
        return RayEngine(address, timeout_s, log_level=log_level, num_cpus=jobs if jobs > 1 else None)
    if name != "local":
        raise EngineUnavailable(f"unknown engine {name!r} (choose from {', '.join(ENGINES)})")
    if address:
        raise EngineUnavailable("--address goes with --engine ray")
    if jobs <= 1 and timeout_s is None:
        return InProcessEngine(log_level)
    return LocalEngine(jobs, timeout_s, log_level=log_level)
