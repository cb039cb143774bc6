"""A campaign's progress as a person reads it: done/total, missions per minute, ETA, failures.

A tqdm bar on a terminal, plain lines otherwise (CI, nohup); either way the lines also go to the
campaign log, so a campaign left running can be followed with ``tail -f``.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any, TextIO

from marted.campaign.mission import MissionResult


class Progress:
    """done/total, rate, ETA and failures: a tqdm bar on a terminal, plain lines otherwise and in
    the campaign log (``campaign.log`` in the out dir)."""

    def __init__(self, total: int, already: int, log_path: Path | None, stream: TextIO | None = None,
                 every_s: float = 10.0) -> None:
        self.total = total
        self.done = already
        self.failures = 0
        self._start_done = already
        self._t0 = time.monotonic()
        self._last_line = -math.inf
        self._last_done = -1
        self._every_s = every_s
        self._stream = stream if stream is not None else sys.stderr
        self._log = log_path.open("a", encoding="utf-8") if log_path is not None else None
        self._bar: Any = None
        if self._stream.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=already, file=self._stream, unit="mission",
                             dynamic_ncols=True, smoothing=0.1)
        self._line(force=True)

    def line(self) -> str:
        elapsed_s = time.monotonic() - self._t0
        new = self.done - self._start_done
        rate_per_min = 60.0 * new / elapsed_s if elapsed_s > 0 and new > 0 else 0.0
        left = self.total - self.done
        eta = f"{left / rate_per_min * 60.0:.0f} s" if rate_per_min > 0 else "?"
        return (f"campaign {self.done}/{self.total} done, {rate_per_min:.1f} missions/min, ETA {eta}, "
                f"failures {self.failures}, elapsed {elapsed_s:.0f} s")

    def _write_log(self, text: str) -> None:
        if self._log is not None:
            self._log.write(time.strftime("%Y-%m-%dT%H:%M:%S ") + text + "\n")
            self._log.flush()

    def _line(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last_line < self._every_s and self.done < self.total:
            return
        if self.done == self._last_done and self.done == self.total:
            return  # the closing line says nothing new
        self._last_line = now
        self._last_done = self.done
        text = self.line()
        self._write_log(text)
        if self._bar is None:
            print(text, file=self._stream, flush=True)

    def note(self, text: str) -> None:
        """A one-off line (a retried or failed mission) in the log and on the screen."""
        self._write_log(text)
        if self._bar is not None:
            self._bar.write(text)
        else:
            print(text, file=self._stream, flush=True)

    def update(self, result: MissionResult) -> None:
        self.done += 1
        if result.status != "done":
            self.failures += 1
        if self._bar is not None:
            self._bar.set_postfix_str(f"failures {self.failures}", refresh=False)
            self._bar.update(1)
        self._line()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        self._line(force=True)
        if self._log is not None:
            self._log.close()
