"""The campaign runner's engines: local processes and a local Ray instance give the same missions,
a worker killed mid-campaign costs a retry and nothing else, a mission over its time is recorded."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from marted.campaign import (
    LocalEngine,
    MissionResult,
    MissionSpec,
    RayEngine,
    deterministic,
    run_campaign,
    summarize,
)
from marted.config import load

# Short missions: the time budget (a hard limit) runs out in the first cycle, after the first
# fixes and sweeps, so the seeds give missions that differ.
DURATION_S = 25.0


def _specs(out: Path, seeds: range) -> list[MissionSpec]:
    base = load("configs/sim.toml").with_updates(mission={"duration_s": DURATION_S})
    return [MissionSpec(f"seed{s:04d}", base.with_updates(sim={"seed": s}), out / f"seed{s:04d}") for s in seeds]


@pytest.mark.slow
def test_ray_and_local_processes_give_identical_summaries(tmp_path: Path) -> None:
    ray = pytest.importorskip("ray")
    seeds = range(8)
    local = run_campaign(_specs(tmp_path / "local", seeds), LocalEngine(2), tmp_path / "local")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = run_campaign(_specs(tmp_path / "ray", seeds), RayEngine(), tmp_path / "ray")
    finally:
        ray.shutdown()
    assert [r.key for r in local] == [r.key for r in on_ray] == [f"seed{s:04d}" for s in seeds]
    assert all(r.status == "done" for r in local + on_ray), [(r.key, r.error) for r in local + on_ray]
    for a, b in zip(local, on_ray, strict=True):
        assert a.summary is not None and b.summary is not None
        # As JSON: NaN (no fix scored yet) compares equal to NaN there.
        assert json.dumps(deterministic(a.summary), sort_keys=True) == json.dumps(deterministic(b.summary),
                                                                                  sort_keys=True), a.key
    # The seeds make different missions: equal summaries are not one mission copied.
    assert len({json.dumps(deterministic(r.summary or {}), sort_keys=True) for r in local}) == len(seeds)


@pytest.mark.slow
def test_a_killed_worker_costs_a_retry_and_every_mission_is_done_once(tmp_path: Path) -> None:
    seen: list[str] = []

    class Counting(LocalEngine):
        """Counts every result the engine hands back, before the campaign keeps it."""

        def run(self, specs, on_result, note):  # type: ignore[no-untyped-def]
            def counted(result: MissionResult) -> None:
                seen.append(result.key)
                on_result(result)

            super().run(specs, counted, note)

    engine = Counting(2)
    killed: list[tuple[int, str]] = []

    def kill_one_mid_mission() -> None:
        deadline = time.monotonic() + 120
        while not killed and time.monotonic() < deadline:
            for pid, (key, started) in engine.busy().items():
                if time.monotonic() - started > 2.0:
                    os.kill(pid, signal.SIGKILL)
                    killed.append((pid, key))
                    break
            time.sleep(0.05)

    specs = _specs(tmp_path, range(4))
    killer = threading.Thread(target=kill_one_mid_mission, daemon=True)
    killer.start()
    results = run_campaign(specs, engine, tmp_path)
    killer.join(timeout=1)
    assert killed, "no worker was killed"
    pid, key = killed[0]
    assert sorted(seen) == [s.key for s in specs]  # every mission came back exactly once
    assert all(r.status == "done" for r in results), [(r.key, r.error) for r in results]
    assert {r.key: r.attempts for r in results} == {s.key: (2 if s.key == key else 1) for s in specs}
    log = (tmp_path / "campaign.log").read_text()
    assert f"mission {key}: worker {pid} lost (exit code -9), retrying (attempt 2)" in log
    for s in specs:
        kept = json.loads((s.run_dir / "result.json").read_text())
        assert kept["status"] == "done" and kept["summary"]["seed"] == int(s.key[4:])


def test_a_mission_over_its_time_is_recorded_as_a_timeout(tmp_path: Path) -> None:
    specs = _specs(tmp_path, range(1))
    results = run_campaign(specs, LocalEngine(1, timeout_s=1.0), tmp_path)
    assert [(r.key, r.status, r.error) for r in results] == [("seed0000", "timeout",
                                                               "timeout: over 1 s of wall time")]
    assert json.loads((tmp_path / "seed0000" / "result.json").read_text())["status"] == "timeout"


# The stuck mission runs on the wall clock (realtime) for far longer than its own time limit;
# the others have none: a fresh worker compiling its kernels on a loaded machine takes its time.
STUCK_TIMEOUT_S = 15.0
STUCK_DURATION_S = 600.0
SHORT_DURATION_S = 5.0


@pytest.mark.slow
@pytest.mark.parametrize("engine_name", ["local", "ray"])
def test_a_mission_over_its_time_is_stopped_and_the_campaign_goes_on(engine_name: str, tmp_path: Path) -> None:
    base = load("configs/sim.toml")
    stuck = MissionSpec("seed0000", base.with_updates(mission={"duration_s": STUCK_DURATION_S}),
                        tmp_path / "seed0000", realtime=True, timeout_s=STUCK_TIMEOUT_S)
    short = base.with_updates(mission={"duration_s": SHORT_DURATION_S})
    # One slot: the missions after the stuck one run only once its timeout has freed it.
    specs = [stuck, *(MissionSpec(f"seed{s:04d}", short.with_updates(sim={"seed": s}), tmp_path / f"seed{s:04d}")
                      for s in (1, 2))]
    t0 = time.monotonic()
    if engine_name == "ray":
        ray = pytest.importorskip("ray")
        ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
        try:
            results = run_campaign(specs, RayEngine(), tmp_path)
            assert not _ray_task_pids(), "the timed-out mission's Ray worker is still running it"
        finally:
            ray.shutdown()
    else:
        engine = LocalEngine(1)
        results = run_campaign(specs, engine, tmp_path)
        assert engine.worker_pids() == []
    wall_s = time.monotonic() - t0
    reason = f"timeout: over {STUCK_TIMEOUT_S:g} s of wall time"
    assert [(r.key, r.status, r.error) for r in results] == [("seed0000", "timeout", reason),
                                                             ("seed0001", "done", ""), ("seed0002", "done", "")]
    assert wall_s < STUCK_DURATION_S  # stopped at its timeout, not run to its end
    kept = json.loads((tmp_path / "seed0000" / "result.json").read_text())
    assert (kept["status"], kept["error"], kept["summary"]) == ("timeout", reason, None)
    assert not (tmp_path / "seed0000" / "summary.json").exists()
    assert summarize(results)["errors"] == [{"key": "seed0000", "status": "timeout", "error": reason}]
    assert f"mission seed0000 timeout: {reason}" in (tmp_path / "campaign.log").read_text()
    for r in results[1:]:
        assert r.summary is not None and r.summary["seed"] == int(r.key[4:])


def _ray_task_pids() -> list[int]:
    """Ray worker processes running a mission now (Ray titles them after the task)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                cmdline = (proc / "cmdline").read_bytes()
            except OSError:
                continue
            if cmdline.startswith(b"ray::run_one"):
                pids.append(int(proc.name))
    return pids


@pytest.mark.slow
def test_a_killed_ray_worker_is_retried_by_ray(tmp_path: Path) -> None:
    ray = pytest.importorskip("ray")
    killed: list[int] = []

    def kill_one() -> None:
        deadline = time.monotonic() + 120
        while not killed and time.monotonic() < deadline:
            pids = _ray_task_pids()
            if pids:
                time.sleep(1.0)  # mid-mission, not at its start
                os.kill(pids[0], signal.SIGKILL)
                killed.append(pids[0])
            time.sleep(0.1)

    specs = _specs(tmp_path, range(3))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        killer = threading.Thread(target=kill_one, daemon=True)
        killer.start()
        results = run_campaign(specs, RayEngine(), tmp_path)
        killer.join(timeout=1)
    finally:
        ray.shutdown()
    assert killed, "no Ray worker was killed"
    assert [r.key for r in results] == [s.key for s in specs]
    assert all(r.status == "done" for r in results), [(r.key, r.error) for r in results]


@pytest.mark.slow
def test_a_mission_crashing_in_a_worker_leaves_the_campaign_and_its_json(tmp_path: Path,
                                                                         capsys: pytest.CaptureFixture[str]) -> None:
    from marted.cli import main as cli_main

    (tmp_path / "seed0001").write_text("a file where the mission's directory should go\n")
    # Long enough for a cycle: the mission that runs succeeds, only the crashed one fails.
    code = cli_main(["sim", "--config", "configs/sim.toml", "--seed", "0", "--runs", "2", "--jobs", "2",
                     "--duration-s", "200", "--out", str(tmp_path)])
    campaign = json.loads((tmp_path / "campaign.json").read_text())
    assert code == 1 and json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == campaign
    assert campaign["runs"] == 2 and campaign["failures"] == 1
    [error] = campaign["errors"]
    assert error["key"] == "seed0001" and error["status"] == "failed"
    assert error["error"].startswith(("FileExistsError", "NotADirectoryError")), error
    assert json.loads((tmp_path / "seed0000" / "result.json").read_text())["status"] == "done"
