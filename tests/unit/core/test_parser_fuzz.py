"""Fuzzing every input parser: whatever the bytes, only the parser's documented error escapes.

Each parser gets a few hundred cases: valid files mutated byte by byte (flips, digits written
into headers, insertions, deletions, truncation) and plain random input. A parser may accept
a mutated file (many mutations stay valid) but must never raise anything else, and what it
accepts must hold the invariants its callers rely on (finite grids, N x 3 clouds, ...).
"""

from __future__ import annotations

import io
import math
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from marted.attitude import imu_csv
from marted.attitude.zeroing import RoverMoving
from marted.config import Config, ConfigError, load, parse
from marted.io.grid import GridFormatError, parse_pgm, read_grid, write_grid
from marted.io.pcd import CloudFormatError, read_cloud, write_pcd
from marted.io.recording import Recording, read_recording
from marted.io.recording_schemas import RecordingFileError
from marted.io.scans import ScanFileError, parse_scan_csv
from marted.messages import Cell, OccupancyGrid

# A few hundred cases a parser in CI; MARTED_FUZZ_CASES=5000 for a deeper run.
CASES = int(os.environ.get("MARTED_FUZZ_CASES", "300"))
FUZZ = settings(max_examples=CASES, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                          HealthCheck.too_slow])
REPO = Path(__file__).resolve().parents[3]


@st.composite
def mutated(draw: st.DrawFn, seed: bytes) -> bytes:
    """``seed`` with up to 8 random edits, or (one case in ten) random bytes."""
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=2 * len(seed) + 16))
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, 8))):
        if not data:
            break
        i = draw(st.integers(0, len(data) - 1))
        op = draw(st.sampled_from(("flip", "digit", "insert", "delete", "truncate")))
        if op == "flip":
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "digit":
            data[i] = draw(st.sampled_from(b"0123456789 \n-.e#"))
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del data[i:i + draw(st.integers(1, 8))]
        else:
            del data[i:]
    return bytes(data)


@pytest.fixture(scope="module")
def workdir() -> Iterator[Path]:
    with tempfile.TemporaryDirectory() as tmp:
        yield Path(tmp)


# -- config -----------------------------------------------------------------------------------

SIM_TOML = (REPO / "configs" / "sim.toml").read_bytes()
ROVER_TOML = (REPO / "configs" / "rover.toml").read_bytes()


@FUZZ
@given(data=st.one_of(mutated(SIM_TOML), mutated(ROVER_TOML)))
def test_config_file_fuzz(data: bytes, workdir: Path) -> None:
    path = workdir / "c.toml"
    path.write_bytes(data)
    try:
        config = load(path)
    except ConfigError as err:
        assert err.problems and all(isinstance(p, str) and p for p in err.problems)
        return
    assert isinstance(config, Config)


_SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-(2**70), 2**70),
                     st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
_SECTIONS = sorted(Config.model_fields)


@FUZZ
@given(doc=st.dictionaries(st.sampled_from([*_SECTIONS, "bogus"]),
                           st.one_of(_SCALARS, st.dictionaries(st.text(max_size=24), st.one_of(
                               _SCALARS, st.lists(_SCALARS, max_size=3)), max_size=4)), max_size=4))
def test_config_document_fuzz(doc: dict[str, object]) -> None:
    try:
        parse(doc, "<fuzz>")
    except ConfigError as err:
        assert err.problems


# -- 2D scans ---------------------------------------------------------------------------------

GOOD_SCAN = "".join(f"{2.0 + 0.001 * k:.3f}\n" for k in range(1081)).encode()
GOOD_SCAN2 = ("angle_deg,range_m\n" + "".join(f"{-135 + 0.25 * k},{1.5}\n" for k in range(200))).encode()


@FUZZ
@given(data=st.one_of(mutated(GOOD_SCAN), mutated(GOOD_SCAN2)))
def test_scan_csv_fuzz(data: bytes) -> None:
    text = data.decode("utf-8", "replace")
    try:
        scan = parse_scan_csv(text, "fuzz.csv")
    except ScanFileError as err:
        assert str(err).startswith("fuzz.csv: ")
        return
    assert scan.angles_rad.shape == scan.ranges_m.shape
    assert np.isfinite(scan.angles_rad).all() and (np.diff(scan.angles_rad) > 0).all()


# -- clouds -----------------------------------------------------------------------------------

def _pcd_bytes(workdir: Path, binary: bool) -> bytes:
    path = workdir / f"seed_{binary}.pcd"
    write_pcd(path, np.arange(30, dtype=float).reshape(10, 3) * 0.1, binary=binary, viewpoint_xyz_m=(0, 0, 0.35))
    return path.read_bytes()


with tempfile.TemporaryDirectory() as _tmp:
    PCD_BINARY = _pcd_bytes(Path(_tmp), True)
    PCD_ASCII = _pcd_bytes(Path(_tmp), False)
# A binary_compressed PCD (fields x y z, 2 points, stored as one LZF literal run of 24 bytes).
_RAW = np.array([[1, 2, 3], [4, 5, 6]], dtype="<f4").T.tobytes()
PCD_COMPRESSED = (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 2\nHEIGHT 1\n"
                  b"POINTS 2\nDATA binary_compressed\n" + (25).to_bytes(4, "little") + (24).to_bytes(4, "little")
                  + bytes([23]) + _RAW)


def _check_cloud(path: Path) -> None:
    try:
        cloud = read_cloud(path)
    except CloudFormatError as err:
        assert str(err).startswith(str(path))
        return
    assert cloud.points_m.ndim == 2 and cloud.points_m.shape[1] == 3 and cloud.points_m.dtype == np.float64
    assert cloud.viewpoint_xyz_m is None or all(math.isfinite(v) for v in cloud.viewpoint_xyz_m)


def test_compressed_seed_reads() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "c.pcd"
        path.write_bytes(PCD_COMPRESSED)
        assert read_cloud(path).points_m.tolist() == [[1, 2, 3], [4, 5, 6]]


@FUZZ
@given(data=st.one_of(mutated(PCD_BINARY), mutated(PCD_ASCII), mutated(PCD_COMPRESSED)))
def test_pcd_fuzz(data: bytes, workdir: Path) -> None:
    path = workdir / "f.pcd"
    path.write_bytes(data)
    _check_cloud(path)


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


NPY_F8 = _npy(np.ones((6, 3)))
NPY_F4_FORTRAN = _npy(np.asfortranarray(np.ones((6, 3), dtype=np.float32)))


@FUZZ
@given(data=st.one_of(mutated(NPY_F8), mutated(NPY_F4_FORTRAN)))
def test_npy_fuzz(data: bytes, workdir: Path) -> None:
    path = workdir / "f.npy"
    path.write_bytes(data)
    _check_cloud(path)


# -- grids ------------------------------------------------------------------------------------

def _grid_seed() -> tuple[bytes, bytes, bytes]:
    cells = np.full((6, 8), Cell.FREE, dtype=np.uint8)
    cells[2, 3] = Cell.CONVEX
    cells[4, 5] = Cell.CONCAVE
    depth = np.full(cells.shape, np.nan)
    depth[4, 5] = 0.04
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "g.yaml"
        write_grid(path, OccupancyGrid(0.5, 0.25, 0.05, cells, depth_m=depth, t_s=1.5))
        return path.read_bytes(), (Path(tmp) / "g.pgm").read_bytes(), (Path(tmp) / "g_depth.pgm").read_bytes()


GRID_YAML, GRID_PGM, GRID_DEPTH = _grid_seed()
P2_PGM = b"P2\n# a comment\n8 6\n255\n" + b" ".join(b"254" for _ in range(48)) + b"\n"


@FUZZ
@given(yaml_bytes=st.one_of(st.just(GRID_YAML), mutated(GRID_YAML)),
       pgm=st.one_of(st.just(GRID_PGM), mutated(GRID_PGM), mutated(P2_PGM)),
       depth=st.one_of(st.just(GRID_DEPTH), mutated(GRID_DEPTH)))
def test_grid_fuzz(yaml_bytes: bytes, pgm: bytes, depth: bytes, workdir: Path) -> None:
    (workdir / "g.yaml").write_bytes(yaml_bytes)
    (workdir / "g.pgm").write_bytes(pgm)
    (workdir / "g_depth.pgm").write_bytes(depth)
    try:
        grid = read_grid(workdir / "g.yaml")
    except GridFormatError as err:
        assert str(err)
        return
    assert grid.cells.ndim == 2 and grid.cells.size > 0 and int(grid.cells.max()) <= max(Cell)
    assert math.isfinite(grid.origin_x_m) and math.isfinite(grid.origin_y_m) and grid.resolution_m > 0


@FUZZ
@given(data=st.one_of(mutated(GRID_PGM), mutated(GRID_DEPTH), mutated(P2_PGM)))
def test_pgm_fuzz(data: bytes) -> None:
    try:
        pixels, maxval = parse_pgm(data, "f.pgm")
    except GridFormatError as err:
        assert str(err).startswith("f.pgm: ")
        return
    assert pixels.ndim == 2 and int(pixels.max(initial=0)) <= maxval


# -- IMU CSV ----------------------------------------------------------------------------------

IMU_CSV = (imu_csv.HEADER and ",".join(imu_csv.HEADER) + "\n"
           + "".join(f"{16 * k},0.001,-0.002,-1.0,0.01,0.0,-0.01\n" for k in range(260))).encode()


@FUZZ
@given(data=mutated(IMU_CSV))
def test_imu_csv_fuzz(data: bytes) -> None:
    config = Config()
    reports: list[tuple[int, str]] = []
    try:
        lines = list(imu_csv.run(imu_csv.parse(data.decode("utf-8", "replace").splitlines()), config.attitude,
                                 config.imu.data_interval_ms, "fused", lambda n, r: reports.append((n, r))))
    except (imu_csv.ImuCsvError, RoverMoving) as err:
        assert str(err)
        return
    assert lines[0] == imu_csv.OUTPUT_HEADER
    for line in lines[1:]:
        assert all(math.isfinite(float(v)) for v in line.split(",")[1:])


# -- MCAP -------------------------------------------------------------------------------------

def _recording_seed() -> bytes:
    from marted.clock import ManualClock
    from marted.io.recorder import Recorder
    from marted.messages import DriveCommand

    clock = ManualClock(0.0)
    with tempfile.TemporaryDirectory() as tmp:
        rec = Recorder(Config(), clock, out_dir=Path(tmp))
        with rec:
            for k in range(200):
                clock.advance(0.05)
                rec.drive(DriveCommand(t_s=clock.now_s(), left_m_s=0.01 * k, right_m_s=0.0))
                rec.state(clock.now_s(), "drive", f"step {k}")
            path = rec.path
        assert path is not None
        return path.read_bytes()


MCAP = _recording_seed()


@FUZZ
@given(data=mutated(MCAP))
def test_mcap_fuzz(data: bytes, workdir: Path) -> None:
    path = workdir / "f.mcap"
    path.write_bytes(data)
    try:
        recording = read_recording(path)
    except RecordingFileError as err:
        assert str(err).startswith(str(path))
        return
    assert isinstance(recording, Recording)
    # What is read is what was written: any damage before the end is refused, not half-read.
    if recording.complete:
        assert len(recording.messages) == 400
    for m in recording.messages:
        m.decode()


def test_mcap_cut_off_by_a_crash_still_reads(workdir: Path) -> None:
    path = workdir / "cut.mcap"
    path.write_bytes(MCAP[:len(MCAP) * 2 // 3])
    recording = read_recording(path)
    assert not recording.complete and 0 < len(recording.messages) < 400


def test_mcap_damaged_in_the_middle_is_refused(workdir: Path) -> None:
    from mcap.reader import make_reader

    chunks = make_reader(io.BytesIO(MCAP)).get_summary().chunk_indexes
    middle = chunks[len(chunks) // 2]
    data = bytearray(MCAP)
    data[middle.chunk_start_offset + middle.chunk_length - 20] ^= 0xFF
    path = workdir / "damaged.mcap"
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingFileError, match=r"damaged.mcap is corrupt near byte \d+ of \d+"):
        read_recording(path)


def test_mcap_chunk_turned_into_an_unknown_record_is_refused(workdir: Path) -> None:
    """MCAP readers skip unknown record kinds: a damaged opcode would drop a chunk without a word."""
    from mcap.reader import make_reader

    first = make_reader(io.BytesIO(MCAP)).get_summary().chunk_indexes[0]
    data = bytearray(MCAP)
    data[first.chunk_start_offset] = 0x7F
    path = workdir / "skipped.mcap"
    path.write_bytes(bytes(data))
    with pytest.raises(RecordingFileError, match=r"skipped.mcap is corrupt: its summary counts 400 messages, "
                                                 r"\d+ could be read"):
        read_recording(path)
