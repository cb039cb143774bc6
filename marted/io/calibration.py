"""The gravity calibration file: JSON written atomically, read back with every field checked.

The daemon and ``marted zero-gyro`` keep the last calibration here (``attitude.calibration_path``
under the state directory); a crash while writing leaves the old file or the new one, never half
of one (:func:`marted.io.atomic.write_atomic`).
"""

from __future__ import annotations

import json
from pathlib import Path

from marted.attitude.zeroing import Calibration, ZeroingError
from marted.io.atomic import write_atomic


def write_calibration(path: str | Path, calibration: Calibration) -> Path:
    """Replace the calibration file atomically (parents created); raises OSError on failure."""
    data = (json.dumps(calibration.to_json(), indent=2, sort_keys=True) + "\n").encode("utf-8")
    return write_atomic(path, data)


def read_calibration(path: str | Path) -> Calibration:
    """The calibration in ``path``; :class:`ZeroingError` says why it cannot be used."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ZeroingError(f"cannot read calibration {p}: {err}") from err
    if not isinstance(doc, dict):
        raise ZeroingError(f"calibration {p} is not a JSON object")
    return Calibration.from_json(doc)
