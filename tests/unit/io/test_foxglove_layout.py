"""The shipped Foxglove layout names only channels and fields that marted records."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from marted.io import recording_schemas

LAYOUT = Path(__file__).resolve().parents[3] / "tools" / "foxglove" / "marted-layout.json"
# Topic -> schema name, as the recorder writes them (see marted.io.recorder).
TOPICS = {"/imu": "marted.ImuSample", "/gimbal": "marted.GimbalState", "/attitude": "marted.Attitude",
          "/drive": "marted.DriveCommand", "/odometry": "marted.WheelOdometry", "/state": "marted.State",
          "/grid": "foxglove.Grid", "/scan": "foxglove.LaserScan", "/cloud": "foxglove.PointCloud",
          "/plan": "foxglove.SceneUpdate", "/obstacles": "foxglove.SceneUpdate", "/pose": "foxglove.PoseInFrame",
          "/fix": "foxglove.PoseInFrame", "/log": "foxglove.Log"}


def _panels(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    return _panels(node["first"]) + _panels(node["second"])


def test_layout_panels_are_all_placed_and_configured() -> None:
    doc = json.loads(LAYOUT.read_text(encoding="utf-8"))
    placed = _panels(doc["layout"])
    assert sorted(placed) == sorted(doc["configById"])
    kinds = {p.split("!")[0] for p in placed}
    assert {"3D", "Plot", "Log", "StateTransitions"} <= kinds


def test_layout_paths_name_recorded_fields() -> None:
    doc = json.loads(LAYOUT.read_text(encoding="utf-8"))
    paths: list[str] = []
    for panel_id, cfg in doc["configById"].items():
        if panel_id.startswith(("Plot!", "StateTransitions!")):
            paths += [p["value"] for p in cfg["paths"]]
        if panel_id.startswith("3D!"):
            assert set(cfg["topics"]) <= set(TOPICS)
        if panel_id.startswith("Log!"):
            assert TOPICS[cfg["topicToRender"]] == "foxglove.Log"
    assert len(paths) >= 10
    for path in paths:
        m = re.fullmatch(r"(/[a-z_/]+)\.([a-z_]+)(\[\d\])?", path)
        assert m, path
        topic, field, index = m.groups()
        schema = json.loads(recording_schemas.SCHEMAS[TOPICS[topic]].data)
        prop = schema["properties"][field]
        assert ("array" in prop["type"]) == (index is not None), path
        if field != "state":
            assert "description" in prop, f"{path}: no unit in the schema"
