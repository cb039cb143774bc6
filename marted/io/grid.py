"""Occupancy grids on disk: the ROS map_server format (YAML + PGM) with marted's classes.

``NAME.yaml`` holds ``image``, ``resolution`` (m per cell), ``origin`` ([x, y, 0]: the arena
position of cell (0, 0)'s lower-left corner), ``negate``, ``occupied_thresh``, ``free_thresh``,
``mode`` and marted's ``marted_classes`` ({free: 254, convex: 0, concave: 50, unknown: 205}),
``marted_depth_image`` (crater depths, only when known) and ``marted_t_s`` (shared clock).
``NAME.pgm`` is an 8-bit P5 PGM whose first row is the top of the map (largest y), as in ROS;
with occupancy ``p = (255 - v) / 255`` a plain ROS reader sees free, occupied (convex, concave)
and unknown. ``NAME_depth.pgm`` is a 16-bit P5 PGM of depths in mm, 0 for none. Plain ROS maps
(no ``marted_classes``; trinary, scale or raw mode; P2, P5 or, through Pillow, PNG) are read too.

Pillow writes the PGMs. They are read here, not by Pillow, which ignores bytes after the data
(one corrupt header digit shifts the map), clamps values above maxval and rescales any other
maxval than 255 or 65535 (depths in mm would change): all errors here (:class:`GridFormatError`),
as are unknown YAML keys and images that are not bounded regular files beside the YAML.
"""

from __future__ import annotations

import io
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import yaml

from marted.errors import BadInput
from marted.io.atomic import write_atomic
from marted.messages import Cell, OccupancyGrid

CLASS_VALUES: dict[str, int] = {"free": 254, "convex": 0, "concave": 50, "unknown": 205}
_CLASS_OF_NAME = {"free": Cell.FREE, "convex": Cell.CONVEX, "concave": Cell.CONCAVE, "unknown": Cell.UNKNOWN}
OCCUPIED_THRESH = 0.65
FREE_THRESH = 0.196
_MAX_DEPTH_MM = 65535
MAX_FILE_BYTES = 64 << 20
MAX_CELLS = 16_000_000
_KEYS = frozenset({"image", "resolution", "origin", "negate", "occupied_thresh", "free_thresh", "mode",
                   "marted_classes", "marted_depth_image", "marted_t_s"})


class GridFormatError(BadInput):
    """A grid file that cannot be read (or a grid that cannot be written)."""


# ---------------------------------------------------------------------------------------------
# PGM
# ---------------------------------------------------------------------------------------------


def _pgm_tokens(data: bytes, count: int, path: str) -> tuple[list[int], int]:
    """The first ``count`` header integers after the magic, and the offset past the header."""
    pos = 2
    tokens: list[int] = []
    n = len(data)
    while len(tokens) < count:
        while pos < n and (data[pos:pos + 1].isspace() or data[pos] == ord("#")):
            if data[pos] == ord("#"):
                while pos < n and data[pos] not in b"\r\n":
                    pos += 1
            else:
                pos += 1
        start = pos
        while pos < n and data[pos:pos + 1].isdigit():
            pos += 1
        if start == pos or pos - start > 9:
            raise GridFormatError(f"{path}: truncated or malformed PGM header")
        tokens.append(int(data[start:pos]))
    return tokens, pos


def parse_pgm(data: bytes, path: str = "<pgm>") -> tuple[npt.NDArray[np.uint16], int]:
    """(pixels [row, col] with row 0 at the top, maxval) of a P5 or P2 PGM."""
    magic = data[:2]
    if magic not in (b"P5", b"P2"):
        raise GridFormatError(f"{path}: not a PGM image (magic {magic!r}, expected P5 or P2)")
    (width, height, maxval), pos = _pgm_tokens(data, 3, path)
    if width <= 0 or height <= 0:
        raise GridFormatError(f"{path}: PGM size {width} x {height} is empty")
    if width * height > MAX_CELLS:
        raise GridFormatError(f"{path}: PGM size {width} x {height} is above {MAX_CELLS} cells")
    if not 0 < maxval <= 65535:
        raise GridFormatError(f"{path}: PGM maxval {maxval} outside 1..65535")
    count = width * height
    if magic == b"P5":
        pos += 1  # exactly one whitespace byte ends the header
        size = 2 if maxval > 255 else 1
        body = data[pos:pos + count * size]
        if len(body) != count * size:
            raise GridFormatError(f"{path}: PGM data truncated ({len(body)} of {count * size} bytes)")
        if len(data) != pos + count * size:
            raise GridFormatError(f"{path}: {len(data) - pos - count * size} byte(s) after the PGM data "
                                  f"(a corrupt header? {width} x {height} needs {count * size})")
        dtype = np.dtype(">u2") if size == 2 else np.dtype(np.uint8)
        pixels = np.frombuffer(body, dtype=dtype).astype(np.uint16)
    else:
        tokens = data[pos:].split()
        if len(tokens) != count:
            raise GridFormatError(f"{path}: ASCII PGM has {len(tokens)} values, {width} x {height} needs {count}")
        if any(not t.isdigit() or len(t) > 5 for t in tokens):
            raise GridFormatError(f"{path}: ASCII PGM data holds a value that is not an integer 0..65535")
        pixels = np.asarray([int(t) for t in tokens], dtype=np.int64)
        if int(pixels.max(initial=0)) > maxval:
            raise GridFormatError(f"{path}: PGM value {int(pixels.max())} above maxval {maxval}")
        pixels = pixels.astype(np.uint16)
    if int(pixels.max(initial=0)) > maxval:
        raise GridFormatError(f"{path}: PGM value {int(pixels.max())} above maxval {maxval}")
    return pixels.reshape(height, width), maxval


def format_pgm(pixels: npt.NDArray[Any], maxval: int) -> bytes:
    """A binary P5 PGM of ``pixels`` (row 0 at the top) by Pillow: 8-bit for maxval 255, 16-bit
    big-endian for 65535 (the only two Pillow writes)."""
    from PIL import Image

    if maxval not in (255, 65535):
        raise ValueError(f"PGM maxval must be 255 or 65535, got {maxval}")
    image = Image.fromarray(np.ascontiguousarray(pixels, dtype=np.uint8 if maxval == 255 else np.uint16))
    out = io.BytesIO()
    image.save(out, format="PPM")
    return out.getvalue()


def _read_file(path: Path, what: str) -> bytes:
    """The bytes of a regular file of at most ``MAX_FILE_BYTES``."""
    try:
        if not path.is_file():
            raise GridFormatError(f"{path}: cannot read {what}: "
                                  f"{'not a regular file' if path.exists() else 'no such file'}")
        if path.stat().st_size > MAX_FILE_BYTES:
            raise GridFormatError(f"{path}: {what} is larger than {MAX_FILE_BYTES} bytes")
        return path.read_bytes()
    except OSError as err:
        raise GridFormatError(f"{path}: cannot read {what}: {err.strerror or err}") from err


def _beside(path_yaml: Path, name: str, key: str) -> Path:
    """The file ``name`` beside the YAML; a path elsewhere (``../x``, ``/dev/zero``) is refused."""
    if name in (".", "..") or "/" in name or "\\" in name or "\0" in name:
        raise GridFormatError(f"{path_yaml}: {key} must be a file name beside the YAML, got {name!r}")
    return path_yaml.parent / name


def _read_image(path: Path) -> npt.NDArray[np.float64]:
    """Pixels scaled to 0..255 (row 0 at the top)."""
    data = _read_file(path, "map image")
    if data[:2] in (b"P5", b"P2"):
        pixels, maxval = parse_pgm(data, str(path))
        values = pixels.astype(np.float64)
        return values if maxval == 255 else np.rint(values * 255.0 / maxval)
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as img:
            if img.width * img.height > MAX_CELLS:
                raise GridFormatError(f"{path}: image size {img.width} x {img.height} is above {MAX_CELLS} cells")
            img.load()
            arr: npt.NDArray[Any] = np.asarray(img if img.mode == "L" else img.convert("RGBA"))
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError) as err:
        raise GridFormatError(f"{path}: not a readable map image ({err})") from err
    if arr.ndim == 3:
        # map_server averages the colour channels (alpha ignored).
        mean: npt.NDArray[np.float64] = np.rint(arr[..., :3].astype(np.float64).mean(axis=2))
        return mean
    return np.asarray(arr, dtype=np.float64)


# ---------------------------------------------------------------------------------------------
# YAML + grid
# ---------------------------------------------------------------------------------------------


def _number(meta: dict[str, Any], key: str, path: str, default: float | None = None) -> float:
    if key not in meta:
        if default is None:
            raise GridFormatError(f"{path}: missing key {key!r}")
        return default
    value = meta[key]
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise GridFormatError(f"{path}: {key} must be a finite number, got {value!r}")
    return float(value)


def _classes(meta: dict[str, Any], path: str) -> dict[int, Cell] | None:
    raw = meta.get("marted_classes")
    if raw is None:
        return None
    if not isinstance(raw, dict) or set(raw) != set(CLASS_VALUES):
        raise GridFormatError(f"{path}: marted_classes must map exactly {sorted(CLASS_VALUES)} to pixel values")
    out: dict[int, Cell] = {}
    for name, value in raw.items():
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 255:
            raise GridFormatError(f"{path}: marted_classes.{name} must be an integer 0..255, got {value!r}")
        if value in out:
            raise GridFormatError(f"{path}: marted_classes gives pixel value {value} to two classes")
        out[value] = _CLASS_OF_NAME[name]
    return out


def read_grid(path_yaml: str | os.PathLike[str]) -> OccupancyGrid:
    """Read a map_server YAML (and its images) into an :class:`OccupancyGrid`."""
    path = Path(path_yaml)
    try:
        text = _read_file(path, "map YAML").decode("utf-8")
    except UnicodeDecodeError as err:
        raise GridFormatError(f"{path}: cannot read map YAML: not UTF-8 text") from err
    try:
        meta = yaml.safe_load(text)
    except (yaml.YAMLError, RecursionError) as err:
        raise GridFormatError(f"{path}: not valid YAML: {' '.join(str(err).split())[:200]}") from err
    if not isinstance(meta, dict):
        raise GridFormatError(f"{path}: map YAML must be a mapping of keys, got {type(meta).__name__}")
    where = str(path)
    unknown = sorted(str(k) for k in meta if k not in _KEYS)
    if unknown:
        raise GridFormatError(f"{where}: unknown key(s) {', '.join(unknown)} (known: {', '.join(sorted(_KEYS))})")
    image = meta.get("image")
    if not isinstance(image, str) or not image:
        raise GridFormatError(f"{where}: missing or empty key 'image'")
    resolution = _number(meta, "resolution", where)
    if not 0.001 <= resolution <= 10.0:
        raise GridFormatError(f"{where}: resolution must be within 0.001..10 m, got {resolution}")
    origin = meta.get("origin")
    if (not isinstance(origin, list) or len(origin) not in (2, 3)
            or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                       and abs(v) <= 1e6 for v in origin)):
        raise GridFormatError(f"{where}: origin must be [x, y, yaw] of finite numbers, got {origin!r}")
    if len(origin) == 3 and abs(float(origin[2])) > 1e-9:
        raise GridFormatError(f"{where}: origin yaw {origin[2]} is not supported (grids are axis-aligned)")
    negate = meta.get("negate", 0)
    if negate not in (0, 1) or isinstance(negate, bool):
        raise GridFormatError(f"{where}: negate must be 0 or 1, got {negate!r}")
    occ = _number(meta, "occupied_thresh", where, OCCUPIED_THRESH)
    free = _number(meta, "free_thresh", where, FREE_THRESH)
    if not 0.0 <= free < occ <= 1.0:
        raise GridFormatError(f"{where}: need 0 <= free_thresh < occupied_thresh <= 1, got {free}, {occ}")
    mode = meta.get("mode", "trinary")
    if mode not in ("trinary", "scale", "raw"):
        raise GridFormatError(f"{where}: mode must be trinary, scale or raw, got {mode!r}")
    t_s = _number(meta, "marted_t_s", where, 0.0)
    classes = _classes(meta, where)

    pixels = _read_image(_beside(path, image, "image"))
    if classes is not None:
        lut = np.full(256, 255, dtype=np.uint8)
        for value, cell in classes.items():
            lut[value] = cell
        codes = lut[pixels.astype(np.int64).clip(0, 255)]
        bad = codes == 255
        if bad.any():
            values = sorted({int(v) for v in pixels[bad].ravel()[:1000]})[:5]
            raise GridFormatError(f"{where}: {int(bad.sum())} pixel(s) match no marted class "
                                  f"(values {values}, classes {meta['marted_classes']})")
        cells = codes.astype(np.uint8)
    elif mode == "raw":
        cells = np.full(pixels.shape, Cell.UNKNOWN, dtype=np.uint8)
        known = pixels <= 100
        cells[known & (pixels > occ * 100.0)] = Cell.CONVEX
        cells[known & (pixels < free * 100.0)] = Cell.FREE
    else:
        p = pixels / 255.0 if negate else (255.0 - pixels) / 255.0
        cells = np.full(pixels.shape, Cell.UNKNOWN, dtype=np.uint8)
        cells[p > occ] = Cell.CONVEX
        cells[p < free] = Cell.FREE
    depth = None
    depth_name = meta.get("marted_depth_image")
    if depth_name is not None:
        if not isinstance(depth_name, str) or not depth_name:
            raise GridFormatError(f"{where}: marted_depth_image must be a file name, got {depth_name!r}")
        dpath = _beside(path, depth_name, "marted_depth_image")
        data = _read_file(dpath, "depth image")
        dpix, dmax = parse_pgm(data, str(dpath))
        if dpix.shape != pixels.shape:
            raise GridFormatError(f"{dpath}: depth image {dpix.shape[1]} x {dpix.shape[0]} does not match "
                                  f"map image {pixels.shape[1]} x {pixels.shape[0]}")
        if dmax <= 255:
            raise GridFormatError(f"{dpath}: depth image must be 16-bit (maxval > 255), got maxval {dmax}")
        depth = np.where(dpix > 0, dpix.astype(np.float64) / 1000.0, np.nan)[::-1].copy()
    return OccupancyGrid(origin_x_m=float(origin[0]), origin_y_m=float(origin[1]), resolution_m=resolution,
                         cells=np.ascontiguousarray(cells[::-1]), depth_m=depth, t_s=t_s)


def write_grid(path_yaml: str | os.PathLike[str], grid: OccupancyGrid) -> None:
    """Write ``grid`` as ``path_yaml`` plus ``<stem>.pgm`` (and ``<stem>_depth.pgm``) beside it."""
    path = Path(path_yaml)
    cells = grid.cells
    if not isinstance(cells, np.ndarray) or cells.ndim != 2 or cells.size == 0:
        raise GridFormatError(f"{path}: grid cells must be a non-empty 2-D array")
    if cells.dtype != np.uint8 or int(cells.max()) > max(Cell):
        raise GridFormatError(f"{path}: grid cells must be uint8 Cell classes 0..{max(Cell)}")
    for name, value in (("resolution_m", grid.resolution_m), ("origin_x_m", grid.origin_x_m),
                        ("origin_y_m", grid.origin_y_m), ("t_s", grid.t_s)):
        if not math.isfinite(value):
            raise GridFormatError(f"{path}: grid {name} must be finite, got {value!r}")
    if grid.resolution_m <= 0.0:
        raise GridFormatError(f"{path}: grid resolution_m must be > 0, got {grid.resolution_m}")
    lut = np.zeros(len(Cell), dtype=np.uint8)
    for name, value in CLASS_VALUES.items():
        lut[_CLASS_OF_NAME[name]] = value
    image_name = f"{path.stem}.pgm"
    meta: dict[str, Any] = {
        "image": image_name,
        "resolution": float(grid.resolution_m),
        "origin": [float(grid.origin_x_m), float(grid.origin_y_m), 0.0],
        "negate": 0,
        "occupied_thresh": OCCUPIED_THRESH,
        "free_thresh": FREE_THRESH,
        "mode": "trinary",
        "marted_classes": dict(CLASS_VALUES),
        "marted_t_s": float(grid.t_s),
    }
    depth_bytes = None
    if grid.depth_m is not None:
        depth = np.asarray(grid.depth_m, dtype=np.float64)
        if depth.shape != cells.shape:
            raise GridFormatError(f"{path}: depth shape {depth.shape} does not match cells {cells.shape}")
        finite = np.isfinite(depth)
        if (depth[finite] < 0).any():
            raise GridFormatError(f"{path}: crater depths must be >= 0")
        mm = np.zeros(cells.shape, dtype=np.int64)
        # Depth 0 would read back as "no depth": keep at least 1 mm where a depth is known.
        mm[finite] = np.clip(np.rint(depth[finite] * 1000.0), 1, _MAX_DEPTH_MM)
        if finite.any():
            meta["marted_depth_image"] = f"{path.stem}_depth.pgm"
            depth_bytes = format_pgm(mm[::-1], _MAX_DEPTH_MM)
    image_bytes = format_pgm(lut[cells][::-1], 255)
    text = yaml.safe_dump(meta, sort_keys=False, default_flow_style=None)
    if not path.parent.is_dir():
        raise GridFormatError(f"{path}: cannot write grid: no directory {path.parent}")
    try:
        write_atomic(path.parent / image_name, image_bytes)
        if depth_bytes is not None:
            write_atomic(path.parent / meta["marted_depth_image"], depth_bytes)
        write_atomic(path, text.encode("utf-8"))
    except OSError as err:
        raise GridFormatError(f"{path}: cannot write grid: {err.strerror or err}") from err
