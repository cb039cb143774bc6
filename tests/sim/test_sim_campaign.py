"""``marted sim --runs K [--jobs N]``: a seeded campaign, in one process or side by side."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from marted.cli import main as cli_main


def _campaign(tmp_path: Path, name: str, jobs: int, capsys: pytest.CaptureFixture[str]) -> dict[str, object]:
    out = tmp_path / name
    code = cli_main(["sim", "--config", "configs/sim.toml", "--seed", "3", "--runs", "2", "--jobs", str(jobs),
                     "--duration-s", "45", "--out", str(out)])
    printed = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    written = json.loads((out / "campaign.json").read_text())
    assert printed == written
    assert code == (0 if written["failures"] == 0 else 1)
    for seed in (3, 4):
        summary = json.loads((out / f"seed{seed:04d}" / "summary.json").read_text())
        assert summary["seed"] == seed and (out / f"seed{seed:04d}" / "grid.yaml").exists()
    return written


def test_campaign_side_by_side_equals_one_by_one(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    one = _campaign(tmp_path, "one", 1, capsys)
    two = _campaign(tmp_path, "two", 2, capsys)
    assert one["runs"] == 2
    # Virtual time and seeded noise: the same missions whatever runs them (wall time aside).
    assert {k: v for k, v in one.items() if k != "wall_s_total"} == {k: v for k, v in two.items()
                                                                       if k != "wall_s_total"}


def test_campaign_rejects_zero_jobs(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["sim", "--config", "configs/sim.toml", "--runs", "2", "--jobs", "0"]) == 2
    assert capsys.readouterr().err == "marted sim: --jobs must be within 1..256 (got 0)\n"


@pytest.mark.parametrize("command", ["sim", "study"])
@pytest.mark.parametrize("timeout", ["0", "-1", "nan"])
def test_campaign_rejects_a_timeout_that_is_not_a_positive_time(command: str, timeout: str, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    what = ["--runs", "2"] if command == "sim" else ["--grid", "planning.turn_penalty_m=1,2"]
    out = tmp_path / "out"
    assert cli_main([command, "--config", "configs/sim.toml", *what, "--timeout-s", timeout, "--out", str(out)]) == 2
    shown = {"0": "0.0", "-1": "-1.0", "nan": "nan"}[timeout]
    assert capsys.readouterr().err == f"marted {command}: --timeout-s must be within 0.001..604800 (got {shown})\n"
    assert not out.exists()  # refused before any mission ran
