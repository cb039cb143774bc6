"""Grid files: marted round trip, plain ROS maps, and bad files."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from marted.io.grid import CLASS_VALUES, GridFormatError, format_pgm, parse_pgm, read_grid, write_grid
from marted.messages import Cell, OccupancyGrid


def sample_grid(seed=0, shape=(9, 13)):
    rng = np.random.default_rng(seed)
    cells = rng.integers(0, 4, shape).astype(np.uint8)
    depth = np.where(cells == Cell.CONCAVE, rng.uniform(0.001, 0.3, shape), np.nan)
    return OccupancyGrid(1.25, -0.5, 0.05, cells, depth, 12.5)


def test_round_trip(tmp_path):
    grid = sample_grid()
    write_grid(tmp_path / "sweep.yaml", grid)
    back = read_grid(tmp_path / "sweep.yaml")
    assert np.array_equal(back.cells, grid.cells)
    assert (back.origin_x_m, back.origin_y_m, back.resolution_m, back.t_s) == (1.25, -0.5, 0.05, 12.5)
    assert back.depth_m is not None
    assert np.array_equal(np.isnan(back.depth_m), np.isnan(grid.depth_m))
    known = ~np.isnan(grid.depth_m)
    assert np.max(np.abs(back.depth_m[known] - grid.depth_m[known])) <= 0.0005 + 1e-12  # mm steps
    meta = yaml.safe_load((tmp_path / "sweep.yaml").read_text())
    assert meta["image"] == "sweep.pgm" and meta["marted_depth_image"] == "sweep_depth.pgm"
    assert meta["marted_classes"] == CLASS_VALUES and meta["mode"] == "trinary" and meta["negate"] == 0
    assert meta["origin"] == [1.25, -0.5, 0.0]


def test_image_rows_follow_ros_convention(tmp_path):
    cells = np.zeros((4, 3), dtype=np.uint8)
    cells[3, 0] = Cell.CONVEX  # the top row of the map (largest y)
    cells[0, 2] = Cell.CONCAVE  # bottom row
    write_grid(tmp_path / "m.yaml", OccupancyGrid(0.0, 0.0, 0.1, cells))
    data = (tmp_path / "m.pgm").read_bytes()
    assert data.startswith(b"P5\n3 4\n255\n")
    pixels = np.frombuffer(data[len(b"P5\n3 4\n255\n"):], dtype=np.uint8).reshape(4, 3)
    assert pixels[0, 0] == 0 and pixels[3, 2] == 50 and pixels[1, 1] == 254
    assert not (tmp_path / "m_depth.pgm").exists()
    assert read_grid(tmp_path / "m.yaml").depth_m is None


def test_plain_ros_map_is_read_with_thresholds(tmp_path):
    # 0 black occupied, 254 free, 205 unknown, 100 -> p = 0.61 (unknown), 30 -> p = 0.88 (occupied).
    pixels = np.array([[0, 254, 205], [100, 30, 240]], dtype=np.uint8)
    (tmp_path / "ros.pgm").write_bytes(format_pgm(pixels, 255))
    (tmp_path / "ros.yaml").write_text(
        "image: ros.pgm\nresolution: 0.05\norigin: [-1.0, 2.0, 0.0]\nnegate: 0\n"
        "occupied_thresh: 0.65\nfree_thresh: 0.196\n")
    grid = read_grid(tmp_path / "ros.yaml")
    expected_top = [Cell.CONVEX, Cell.FREE, Cell.UNKNOWN]
    expected_bottom = [Cell.UNKNOWN, Cell.CONVEX, Cell.FREE]
    assert grid.cells.tolist() == [expected_bottom, expected_top]  # row 0 = bottom of the image
    assert (grid.origin_x_m, grid.origin_y_m) == (-1.0, 2.0)
    # negate 1 flips the meaning: white is occupied.
    (tmp_path / "neg.yaml").write_text("image: ros.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 1\n")
    neg = read_grid(tmp_path / "neg.yaml")
    assert neg.cells[1].tolist() == [Cell.FREE, Cell.CONVEX, Cell.CONVEX]


def test_ascii_pgm_with_comments_and_other_maxval(tmp_path):
    (tmp_path / "a.pgm").write_bytes(b"P2\n# made by hand\n3 1\n# max\n15\n0 15 12\n")
    (tmp_path / "a.yaml").write_text("image: a.pgm\nresolution: 0.1\norigin: [0.0, 0.0, 0.0]\n")
    grid = read_grid(tmp_path / "a.yaml")
    # 15 -> 255 (free); 12 -> 204: p = 0.2, unknown.
    assert grid.cells.tolist() == [[Cell.CONVEX, Cell.FREE, Cell.UNKNOWN]]


def test_raw_mode(tmp_path):
    pixels = np.array([[0, 100, 255, 50]], dtype=np.uint8)
    (tmp_path / "r.pgm").write_bytes(format_pgm(pixels, 255))
    (tmp_path / "r.yaml").write_text("image: r.pgm\nresolution: 0.1\norigin: [0, 0, 0]\nmode: raw\n")
    assert read_grid(tmp_path / "r.yaml").cells.tolist() == [
        [Cell.FREE, Cell.CONVEX, Cell.UNKNOWN, Cell.UNKNOWN]]


def test_png_map_through_pillow(tmp_path):
    from PIL import Image

    Image.fromarray(np.array([[0, 254]], dtype=np.uint8), mode="L").save(tmp_path / "p.png")
    (tmp_path / "p.yaml").write_text("image: p.png\nresolution: 0.1\norigin: [0, 0, 0]\n")
    assert read_grid(tmp_path / "p.yaml").cells.tolist() == [[Cell.CONVEX, Cell.FREE]]


@pytest.mark.parametrize("yaml_text,message", [
    ("image: m.pgm\norigin: [0, 0, 0]\n", "missing key 'resolution'"),
    ("image: m.pgm\nresolution: -0.05\norigin: [0, 0, 0]\n", "resolution must be within 0.001..10 m, got -0.05"),
    ("image: m.pgm\nresolution: .nan\norigin: [0, 0, 0]\n", "resolution must be a finite number"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0.5]\n", "origin yaw 0.5 is not supported"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, x]\n", "origin must be"),
    ("resolution: 0.05\norigin: [0, 0, 0]\n", "missing or empty key 'image'"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nnegate: 2\n", "negate must be 0 or 1"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nmode: fancy\n", "mode must be"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nfree_thresh: 0.9\n", "free_thresh < occupied"),
    ("image: [\n", "not valid YAML"),
    ("- a\n- b\n", "must be a mapping"),
    ("image: gone.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n", "cannot read map image"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nmarted_classes: {free: 1}\n", "marted_classes must map"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\n"
     "marted_classes: {free: 254, convex: 0, concave: 0, unknown: 205}\n", "two classes"),
    ("image: m.pgm\nresolution: 0.05\norigin: [0, 0, 0]\nmarted_depth_image: gone.pgm\n", "cannot read depth image"),
])
def test_bad_yaml(tmp_path, yaml_text, message):
    (tmp_path / "m.pgm").write_bytes(format_pgm(np.full((2, 2), 254, dtype=np.uint8), 255))
    (tmp_path / "m.yaml").write_text(yaml_text)
    with pytest.raises(GridFormatError, match=message):
        read_grid(tmp_path / "m.yaml")


@pytest.mark.parametrize("data,message", [
    (b"P6\n2 2\n255\n" + bytes(12), "not a PGM image"),
    (b"P5\n2 2\n255\n" + bytes(3), "data truncated"),
    (b"P5\n2\n", "malformed PGM header"),
    (b"P5\n0 2\n255\n", "is empty"),
    (b"P5\n2 2\n70000\n" + bytes(8), "maxval 70000"),
    (b"P2\n2 1\n10\n3 11\n", "above maxval"),
    (b"P2\n2 1\n10\n3 x\n", "ASCII PGM data holds a value that is not an integer 0..65535"),
])
def test_bad_pgm(data, message):
    with pytest.raises(GridFormatError, match=message):
        parse_pgm(data, "bad.pgm")


def test_pgm_files_are_written_by_pillow_with_exact_bytes():
    assert format_pgm(np.array([[1, 254], [0, 205]], dtype=np.uint8), 255) == b"P5\n2 2\n255\n\x01\xfe\x00\xcd"
    # 16-bit big-endian, maxval 65535: depths in millimetres keep their value.
    depth = np.array([[1, 65535, 300]], dtype=np.uint16)
    assert format_pgm(depth, 65535) == b"P5\n3 1\n65535\n\x00\x01\xff\xff\x01\x2c"
    pixels, maxval = parse_pgm(format_pgm(depth, 65535))
    assert maxval == 65535 and pixels.tolist() == [[1, 65535, 300]]
    with pytest.raises(ValueError, match="PGM maxval must be 255 or 65535, got 1000"):
        format_pgm(depth, 1000)


@pytest.mark.parametrize("data,message", [
    # What Pillow's reader would pass silently: a shifted header, values above maxval.
    (b"P5\n2 1\n255\n\x01\x02\x03\x04", r"2 byte\(s\) after the PGM data \(a corrupt header\? 2 x 1 needs 2\)"),
    (b"P5\n2 1\n100\n\x01\xc8", "PGM value 200 above maxval 100"),
    (b"P5\n2 1\n1000\n\x00\x01\x03\xe9", "PGM value 1001 above maxval 1000"),
])
def test_what_pillow_would_accept_is_an_error(data, message):
    with pytest.raises(GridFormatError, match=message):
        parse_pgm(data, "bad.pgm")


def test_marted_map_with_foreign_pixel_values(tmp_path):
    write_grid(tmp_path / "m.yaml", sample_grid())
    raw = bytearray((tmp_path / "m.pgm").read_bytes())
    raw[-1] = 77
    (tmp_path / "m.pgm").write_bytes(bytes(raw))
    with pytest.raises(GridFormatError, match=r"1 pixel\(s\) match no marted class \(values \[77\]"):
        read_grid(tmp_path / "m.yaml")


def test_depth_image_must_match(tmp_path):
    write_grid(tmp_path / "m.yaml", sample_grid())
    (tmp_path / "m_depth.pgm").write_bytes(format_pgm(np.zeros((2, 2), dtype=np.uint16), 65535))
    with pytest.raises(GridFormatError, match="does not match map image 13 x 9"):
        read_grid(tmp_path / "m.yaml")
    (tmp_path / "m_depth.pgm").write_bytes(format_pgm(np.zeros((9, 13), dtype=np.uint8), 255))
    with pytest.raises(GridFormatError, match="must be 16-bit"):
        read_grid(tmp_path / "m.yaml")


def test_write_rejects_bad_grids_and_leaves_files_alone(tmp_path):
    good = sample_grid()
    write_grid(tmp_path / "m.yaml", good)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    bad = [
        (OccupancyGrid(0, 0, 0.05, np.full((3, 3), 9, dtype=np.uint8)), "Cell classes"),
        (OccupancyGrid(0, 0, float("nan"), good.cells), "resolution_m must be finite"),
        (OccupancyGrid(0, 0, 0.05, good.cells, np.zeros((2, 2))), "depth shape"),
        (OccupancyGrid(0, 0, 0.05, good.cells, np.full(good.cells.shape, -1.0)), "depths must be >= 0"),
        (OccupancyGrid(0, 0, 0.05, np.zeros((0, 3), dtype=np.uint8)), "non-empty 2-D"),
    ]
    for grid, message in bad:
        with pytest.raises(GridFormatError, match=message):
            write_grid(tmp_path / "m.yaml", grid)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    with pytest.raises(GridFormatError, match="cannot write grid"):
        write_grid(tmp_path / "missing_dir" / "m.yaml", good)
