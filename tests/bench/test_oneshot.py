"""The one-shot CLI timing bench: fresh processes against the same call warm."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from marted.bench import oneshot


def test_localize_fresh_and_warm_are_measured(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "oneshot.json"
    assert oneshot.main(["--runs", "1", "--only", "localize", "--json", str(out)]) == 0
    doc = json.loads(out.read_text())["localize"]
    assert doc["runs"] == 1
    assert 0.0 < doc["warm_median_ms"] < 1000.0 and 0.0 < doc["fresh_median_ms"] < 1000.0
    assert doc["ratio"] == pytest.approx(doc["fresh_median_ms"] / doc["warm_median_ms"])
    assert "marted localize" in capsys.readouterr().out


def test_bad_run_count_is_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert oneshot.main(["--runs", "0"]) == 2
    assert capsys.readouterr().err.strip() == "oneshot: --runs must be at least 1"
