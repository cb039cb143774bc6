from __future__ import annotations

import io
import json
import logging

import pytest
import structlog

from marted import logsetup


@pytest.fixture(autouse=True)
def _restore_logging() -> object:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    root.handlers[:] = handlers
    root.setLevel(level)
    structlog.reset_defaults()


def test_json_lines_with_sd_priority_under_systemd(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("JOURNAL_STREAM", "8:1234")
    out = io.StringIO()
    logsetup.configure("info", "auto", stream=out)
    structlog.get_logger("marted.test").warning("imu_stale", age_ms=250)
    logging.getLogger("can.interfaces").error("bus off")  # a stdlib logger, same pipeline
    structlog.get_logger("marted.test").debug("hidden")
    lines = out.getvalue().splitlines()
    assert len(lines) == 2
    assert lines[0].startswith("<4>{") and lines[1].startswith("<3>{")
    first = json.loads(lines[0][3:])
    assert first["event"] == "imu_stale" and first["age_ms"] == 250 and first["level"] == "warning"
    second = json.loads(lines[1][3:])
    assert second["event"] == "bus off" and second["logger"] == "can.interfaces"


def test_console_format_on_a_terminal(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    monkeypatch.delenv("INVOCATION_ID", raising=False)
    out = io.StringIO()
    logsetup.configure("debug", "auto", stream=out)
    structlog.get_logger("marted.test").info("ready", tasks=6)
    text = out.getvalue()
    assert "ready" in text and "tasks" in text and not text.lstrip().startswith("{")
