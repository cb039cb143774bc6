"""Reading a 2D scan from CSV (the ``marted localize`` input).

Two layouts, told apart by the number of fields per row:

* one column: 1081 ranges in metres in UTM-30LX-EW step order (step 0 at -135 deg, counter-
  clockwise, 0.25 deg apart); a value ``<= 0``, ``nan`` or an empty cell means no return;
* two columns ``angle_deg,range_m`` (any number of rows; sorted by angle on reading).

An optional header row (any non-numeric first row) and ``#`` comment lines are skipped. A file
that does not follow this raises :class:`ScanFileError` naming the line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from marted.errors import BadInput
from marted.geometry import LIDAR_STEPS, lidar_step_angles_rad
from marted.messages import FloatArray


class ScanFileError(BadInput):
    """A scan file that cannot be read; the message names the file and the line."""

    def __init__(self, source: str, message: str) -> None:
        self.source = source
        super().__init__(f"{source}: {message}")


@dataclass(frozen=True, slots=True)
class ScanData:
    """An ordered scan: increasing angles (sensor frame) and ranges (NaN: no return)."""

    angles_rad: FloatArray
    ranges_m: FloatArray


def _number(cell: str, source: str, line_no: int, what: str) -> float:
    cell = cell.strip()
    if cell == "":
        return math.nan
    try:
        return float(cell)
    except ValueError:
        raise ScanFileError(source, f"line {line_no}: {what} {cell!r} is not a number") from None


def _range(cell: str, source: str, line_no: int) -> float:
    r = _number(cell, source, line_no, "range")
    # <= 0, empty, NaN or infinite: no return.
    return r if math.isfinite(r) and r > 0.0 else math.nan


def parse_scan_csv(text: str, source: str = "<text>") -> ScanData:
    """Parse the CSV text of one scan (see the module docstring for the layouts)."""
    rows: list[tuple[int, list[str]]] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        if line.lstrip().startswith("#"):
            continue
        rows.append((line_no, line.split(",")))
    if rows:
        first = rows[0][1]
        try:
            [float(c) for c in first if c.strip()]
        except ValueError:
            rows = rows[1:]  # a header row
    if not rows:
        raise ScanFileError(source, "no data rows")
    width = len(rows[0][1])
    for line_no, cells in rows:
        if len(cells) != width:
            raise ScanFileError(source, f"line {line_no}: {len(cells)} fields, expected {width} like the first row")
    if width == 1:
        if len(rows) != LIDAR_STEPS:
            raise ScanFileError(source, f"wrong length: {len(rows)} ranges, a one-column scan needs "
                                        f"{LIDAR_STEPS} (UTM-30LX steps 0..1080)")
        ranges = np.array([_range(cells[0], source, n) for n, cells in rows])
        return ScanData(lidar_step_angles_rad(), ranges)
    if width == 2:
        angles = np.empty(len(rows))
        ranges = np.empty(len(rows))
        for k, (n, cells) in enumerate(rows):
            a = _number(cells[0], source, n, "angle")
            if not math.isfinite(a):
                raise ScanFileError(source, f"line {n}: the angle must be a finite number")
            angles[k] = math.radians(a)
            ranges[k] = _range(cells[1], source, n)
        order = np.argsort(angles, kind="stable")
        angles, ranges = angles[order], ranges[order]
        if angles.size > 1 and not (np.diff(angles) > 0).all():
            raise ScanFileError(source, "two rows have the same angle")
        return ScanData(angles, ranges)
    raise ScanFileError(source, f"{width} fields a row; expected 1 (range_m) or 2 (angle_deg,range_m)")


def read_scan_csv(path: str | Path) -> ScanData:
    """Read one scan file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ScanFileError(str(p), f"cannot read: {getattr(err, 'strerror', None) or err}") from err
    return parse_scan_csv(text, str(p))


def format_scan_csv(ranges_m: FloatArray) -> str:
    """One-column CSV of a 1081-step scan (no return written as an empty cell)."""
    return "".join("\n" if not math.isfinite(r) else f"{r:.4f}\n" for r in ranges_m)
