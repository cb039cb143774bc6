"""The log as a recording channel: every stdlib/structlog record to the recorder's ``/log``.

A log line must never take the daemon down, so a failure to record one is only reported by
the logging module's own error handler.
"""

from __future__ import annotations

import logging
from typing import TYPE_CHECKING

from marted.clock import Clock

if TYPE_CHECKING:
    from marted.io.recorder import Recorder


class RecorderLogHandler(logging.Handler):
    """A stdlib handler writing each record to the recorder's ``/log`` channel."""

    def __init__(self, recorder: Recorder, clock: Clock) -> None:
        super().__init__(logging.DEBUG)
        self._recorder = recorder
        self._clock = clock

    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = record.msg
            if isinstance(msg, dict):
                # structlog's event dict (ProcessorFormatter.wrap_for_formatter).
                event = str(msg.get("event", ""))
                extra = " ".join(f"{k}={v}" for k, v in msg.items()
                                 if k not in ("event", "level", "logger", "timestamp") and not k.startswith("_"))
                text = f"{event} {extra}".strip()
            else:
                text = record.getMessage()
            self._recorder.log(self._clock.now_s(), record.levelname, record.name, text)
        except Exception:  # a log line must never take the daemon down
            self.handleError(record)
