"""Campaign runner and study, without running missions: Ray missing, bad grids, resume, a crashed
mission recorded as data, the statistics of the report."""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from marted import campaign
from marted.campaign import MissionResult, MissionSpec, run_campaign, summarize
from marted.cli import main as cli_main
from marted.config import load
from marted.faults import MissionFault
from marted.study import StudyError, mean_ci, parse_seeds, wilson, write_report


def test_engine_ray_without_ray_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch,
                                                        capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    for argv in (["sim", "--runs", "2", "--engine", "ray", "--out", str(tmp_path / "a")],
                 ["study", "--grid", "planning.turn_penalty_m=1,2", "--engine", "ray", "--out", str(tmp_path / "b")]):
        assert cli_main(argv) == 2
        err = capsys.readouterr().err
        assert "pip install 'marted[ray]'" in err and err.count("\n") == 1, err
    assert not (tmp_path / "a" / "campaign.json").exists()


@pytest.mark.parametrize(("argv", "message"), [
    (["--grid", "perception.rock_min_heigth_m=0.03"],
     "marted study: --grid perception.rock_min_heigth_m: unknown key: perception has no 'rock_min_heigth_m'"),
    (["--grid", "perception.rock_min_height_m=0.03,0.9"],
     "marted study: --grid perception.rock_min_height_m=0.9: perception.rock_min_height_m: Input should be less"),
    (["--grid", "planning.turn_penalty_m=1,,2"], "marted study: --grid 'planning.turn_penalty_m=1,,2': an empty value"),
    (["--grid", "planning=1"], "marted study: --grid planning: a section, not a value"),
    (["--grid", "planning.turn_penalty_m=1", "--seeds", "9-3"], "marted study: --seeds '9-3': 9-3 runs backwards"),
    ([], "marted study: nothing to vary"),
])
def test_bad_study_arguments_are_one_line_and_exit_2(argv: list[str], message: str,
                                                     capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert cli_main(["study", "--out", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(message) and err.count("\n") == 1, err
    assert not (tmp_path / "missions").exists()


def test_seed_ranges() -> None:
    assert parse_seeds("0-3") == [0, 1, 2, 3]
    assert parse_seeds("5,1-2,5") == [5, 1, 2]
    with pytest.raises(StudyError, match="expected seeds like"):
        parse_seeds("a-b")


def test_wilson_and_t_intervals() -> None:
    lo, hi = wilson(10, 10)  # all successes: the interval still has width, unlike p +- z*se
    assert hi == pytest.approx(1.0) and lo == pytest.approx(0.7225, abs=1e-4)
    lo, hi = wilson(5, 10)
    assert (lo, hi) == (pytest.approx(0.2366, abs=1e-4), pytest.approx(0.7634, abs=1e-4))
    mean, mlo, mhi = mean_ci([1.0, 2.0, 3.0])
    assert mean - mlo == pytest.approx(mhi - mean)
    assert mean == 2.0 and mhi - mean == pytest.approx(4.303 * 1.0 / math.sqrt(3), rel=1e-3)
    assert mean_ci([4.0]) == (4.0, 4.0, 4.0)


class _Fake:
    """An engine that makes up results and remembers which missions it was given."""

    def __init__(self, status: Callable[[MissionSpec], str] = lambda s: "done") -> None:
        self.given: list[str] = []
        self.status = status

    def run(self, specs: list[MissionSpec], on_result: Callable[[MissionResult], None],
            note: Callable[[str], None]) -> None:
        for s in specs:
            self.given.append(s.key)
            st = self.status(s)
            summary = {"success": True, "cycles": 2, "collisions": 0, "regolith_kg": 20.0, "seed": s.config.sim.seed,
                       "ended": "time budget used", "max_localization_error_m": 0.001, "wall_s": 1.0}
            on_result(MissionResult(s.key, st, summary if st == "done" else None, "" if st == "done" else "boom",
                                    1, s.params))


def _specs(out: Path, n: int) -> list[MissionSpec]:
    base = load("configs/sim.toml")
    return [MissionSpec(f"seed{k:04d}", base.with_updates(sim={"seed": k}), out / f"seed{k:04d}") for k in range(n)]


def test_resume_skips_missions_already_done(tmp_path: Path) -> None:
    first = _Fake(lambda s: "failed" if s.key == "seed0002" else "done")
    run_campaign(_specs(tmp_path, 3), first, tmp_path)  # type: ignore[arg-type]
    # Interrupted before seed0003 and seed0004 ran; seed0002 failed and runs again.
    second = _Fake()
    results = run_campaign(_specs(tmp_path, 5), second, tmp_path, resume=True)  # type: ignore[arg-type]
    assert second.given == ["seed0002", "seed0003", "seed0004"]
    assert [r.status for r in results] == ["done"] * 5
    assert "resume: 2 missions already done, 3 to run" in (tmp_path / "campaign.log").read_text()
    third = _Fake()
    run_campaign(_specs(tmp_path, 5), third, tmp_path)  # type: ignore[arg-type]
    assert len(third.given) == 5  # without --resume every mission runs again
    # A mission whose config changed since (same key, same directory) is not the one kept.
    changed = _specs(tmp_path, 2)
    changed[1] = MissionSpec(changed[1].key, changed[1].config.with_updates(mission={"duration_s": 30.0}),
                             changed[1].run_dir)
    fourth = _Fake()
    run_campaign(changed, fourth, tmp_path, resume=True)  # type: ignore[arg-type]
    assert fourth.given == ["seed0001"]


def test_a_crashing_mission_is_recorded_as_data_and_the_campaign_goes_on(monkeypatch: pytest.MonkeyPatch,
                                                                         tmp_path: Path) -> None:
    import marted.simrun

    async def crash(config: Any, **_: Any) -> Any:
        if config.sim.seed == 1:
            raise MissionFault({"lidar": "stale scan"})
        raise ValueError("unexpected")

    monkeypatch.setattr(marted.simrun, "run_mission", crash)
    results = run_campaign(_specs(tmp_path, 2), campaign.InProcessEngine(), tmp_path)
    assert [r.status for r in results] == ["failed", "failed"]
    assert results[0].error.startswith("ValueError: unexpected at test_campaign.py:")
    assert results[1].error.startswith("MissionFault: lidar: stale scan at test_campaign.py:")
    summary = summarize(results)
    assert summary["failures"] == 2 and [e["key"] for e in summary["errors"]] == ["seed0000", "seed0001"]
    json.dumps(summary)  # plain data throughout


def test_report_has_one_row_per_mission_and_intervals_per_setting(tmp_path: Path) -> None:
    base = load("configs/sim.toml")
    grid = [("planning.turn_penalty_m", [1.0, 4.0])]
    settings = [{"planning.turn_penalty_m": 1.0}, {"planning.turn_penalty_m": 4.0}]
    specs = [MissionSpec(f"s{i:03d}-seed{k:04d}", base.with_updates(sim={"seed": k}), tmp_path / "m" / str(i * 10 + k),
                         params={"setting": i, **p}) for i, p in enumerate(settings) for k in range(3)]
    results = run_campaign(specs, _Fake(lambda s: "lost" if s.key == "s001-seed0002" else "done"),  # type: ignore[arg-type]
                           tmp_path)
    rows = write_report(results, grid, settings, tmp_path, "test study")
    table = (tmp_path / "missions.csv").read_text().splitlines()
    assert table[0].startswith("key,setting,planning.turn_penalty_m,seed,status,error,attempts,success,cycles")
    assert len(table) == 1 + 6 and table[6].startswith("s001-seed0002,1,4.0,2,lost,boom,1,")
    assert [r["success_rate"] for r in rows] == [1.0, pytest.approx(2 / 3)]
    assert rows[1]["not_finished"] == 1 and rows[0]["cycles_ci95"] == [2.0, 2.0]
    assert (tmp_path / "report.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    page = (tmp_path / "report.html").read_text()
    assert "turn_penalty_m=4.0" in page and 'src="report.png"' in page


def test_the_example_study_file_is_the_grid_of_the_readme() -> None:
    from marted.study import load_study_file, parse_assignment, settings

    study = load_study_file(Path("configs/study-example.toml"))
    base = load(study["config"])
    grid = [parse_assignment(g, base, "--grid", many=True) for g in study["grid"]]
    assert grid == [("perception.rock_min_height_m", [0.03, 0.045, 0.06]), ("planning.turn_penalty_m", [1.0, 2.0, 4.0])]
    assert len(settings(grid)) == 9 and parse_seeds(study["seeds"]) == list(range(20))
    assert [parse_assignment(a, base, "--set", many=False) for a in study["set"]] == [("mission.duration_s", [120.0])]


def test_a_study_file_with_an_unknown_table_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "s.toml").write_text('[grids]\n"planning.turn_penalty_m" = [1, 2]\n')
    assert cli_main(["study", "--study", str(tmp_path / "s.toml"), "--out", str(tmp_path)]) == 2
    assert "unknown table or key 'grids'" in capsys.readouterr().err
