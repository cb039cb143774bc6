"""``marted detect``: cloud files in, JSON and ROS map files out; bad input exits non-zero."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from marted.bench.perception_scenes import thesis_scene
from marted.cli import main
from marted.io.pcd import write_pcd
from marted.messages import Cell


@pytest.fixture(scope="module")
def rock_cloud(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, tuple[float, float], tuple]:
    """A simulated sweep with a 115 mm rock, moved into the CLI convention (sensor over the origin)."""
    s = thesis_scene("rock", 0.115, 1.5, 2)
    cloud = s.sweep.cloud()
    sx, sy, _ = s.sweep.sensor_xyz_m()
    yaw = math.atan2(s.sweep.rotations[0][1, 0], s.sweep.rotations[0][0, 0])
    c, si = math.cos(-yaw), math.sin(-yaw)
    rel = cloud[:, :2] - [sx, sy]
    local = np.column_stack([c * rel[:, 0] - si * rel[:, 1], si * rel[:, 0] + c * rel[:, 1], cloud[:, 2]])
    t = s.truth[0]
    tr = (c * (t.x_m - sx) - si * (t.y_m - sy), si * (t.x_m - sx) + c * (t.y_m - sy))
    d = tmp_path_factory.mktemp("cli")
    write_pcd(d / "sweep.pcd", local)
    np.save(d / "sweep.npy", local)
    return d / "sweep.pcd", d / "sweep.npy", tr, (sx, sy, math.degrees(yaw))


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, dict, str]:
    rc = main(["detect", *argv])
    out, err = capsys.readouterr()
    return rc, (json.loads(out) if out.strip() else {}), err


@pytest.mark.parametrize("method", ["default", "thesis"])
def test_detect_pcd_prints_the_rock(rock_cloud: tuple, capsys: pytest.CaptureFixture[str], method: str) -> None:
    pcd, _, (tx, ty), _ = rock_cloud
    rc, doc, _ = _run(capsys, "--cloud", str(pcd), "--method", method)
    assert rc == 0 and doc["method"] == method
    assert doc["elapsed_ms"] > 0
    rocks = [o for o in doc["obstacles"] if o["kind"] == "rock" and math.hypot(o["x_m"] - tx, o["y_m"] - ty) < 0.12]
    assert rocks, doc["obstacles"]
    assert set(rocks[0]) == {"kind", "x_m", "y_m", "size_m", "height_m", "points"}


def test_detect_npy_writes_a_grid(rock_cloud: tuple, capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from marted.io.grid import read_grid

    _, npy, (tx, ty), _ = rock_cloud
    rc, doc, _ = _run(capsys, "--cloud", str(npy), "--grid-out", str(tmp_path / "g.yaml"))
    assert rc == 0 and doc["grid"] == str(tmp_path / "g.yaml")
    grid = read_grid(tmp_path / "g.yaml")
    assert grid.cells[grid.cell_of(tx, ty)] == Cell.CONVEX


def test_detect_in_the_arena_with_a_pose(rock_cloud: tuple, capsys: pytest.CaptureFixture[str],
                                         tmp_path: Path) -> None:
    from marted.io.grid import read_grid

    pcd, _, (tx, ty), (sx, sy, yaw_deg) = rock_cloud
    rc, doc, _ = _run(capsys, "--cloud", str(pcd), "--pose", f"{sx},{sy},{yaw_deg}",
                      "--grid-out", str(tmp_path / "arena.yaml"))
    assert rc == 0
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    ax, ay = sx + c * tx - s * ty, sy + s * tx + c * ty
    assert any(o["kind"] == "rock" and math.hypot(o["x_m"] - ax, o["y_m"] - ay) < 0.12 for o in doc["obstacles"])
    assert not [o for o in doc["obstacles"] if o["kind"] == "rock" and o["height_m"] > 0.3]  # no walls
    grid = read_grid(tmp_path / "arena.yaml")
    assert grid.cells[grid.cell_of(ax, ay)] == Cell.CONVEX
    assert grid.cells[grid.cell_of(-0.02, 1.0)] == Cell.CONVEX


def test_detect_errors_exit_non_zero(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    np.save(tmp_path / "empty.npy", np.zeros((0, 3)))
    rc, doc, err = _run(capsys, "--cloud", str(tmp_path / "empty.npy"))
    assert rc == 1 and not doc and "no ground in the cloud: the cloud is empty" in err
    (tmp_path / "junk.pcd").write_text("not a cloud\n")
    rc, doc, err = _run(capsys, "--cloud", str(tmp_path / "junk.pcd"))
    assert rc == 2 and "unknown header line" in err
    with pytest.raises(SystemExit):
        main(["detect", "--cloud", "x.npy", "--pose", "1,2"])
