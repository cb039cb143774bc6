"""Point clouds on disk: the PCL PCD format (v0.7, DATA ascii / binary / binary_compressed) and .npy.

A PCD file is a text header (``VERSION FIELDS SIZE TYPE COUNT WIDTH HEIGHT VIEWPOINT POINTS
DATA``, ``#`` comments allowed) followed by the data:

* ``ascii``: one point a line, fields separated by spaces (``nan`` allowed);
* ``binary``: the points packed row by row, little-endian, each field ``SIZE * COUNT`` bytes;
* ``binary_compressed``: uint32 compressed size, uint32 raw size, then an LZF block whose
  raw bytes hold the fields column by column (all x, then all y, ...).

Only ``x y z`` are read back (as float64 metres); other fields (intensity, rgb, ...) are skipped.
``VIEWPOINT tx ty tz qw qx qy qz`` is the sensor pose: :func:`read_cloud` returns its
translation so a file can say where its sensor was. Bad files raise :class:`CloudFormatError`
naming the file and the problem; nothing is guessed.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numba import njit

from marted.hal import MartedError
from marted.messages import FloatArray

_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4",
          ("I", 8): "<i8", ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}
_HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_DEFAULT_VIEWPOINT = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)


class CloudFormatError(MartedError):
    """A cloud file that cannot be read as PCD or as an N x 3 .npy array."""

    def __init__(self, path: str, message: str) -> None:
        self.path = path
        super().__init__(f"{path}: {message}")


@dataclass(frozen=True, slots=True)
class CloudFile:
    """A cloud read from disk: N x 3 points (metres) and the sensor position if the file says it."""

    points_m: FloatArray
    viewpoint_xyz_m: tuple[float, float, float] | None


@njit(cache=True, nogil=True)
def _lzf_decompress(src: np.ndarray, out_len: int) -> np.ndarray:
    """LZF (liblzf) decompression; returns an empty array on corrupt input."""
    out = np.zeros(out_len, dtype=np.uint8)
    ip = 0
    op = 0
    n = src.shape[0]
    while ip < n:
        ctrl = int(src[ip])
        ip += 1
        if ctrl < 32:  # literal run of ctrl + 1 bytes
            length = ctrl + 1
            if ip + length > n or op + length > out_len:
                return np.zeros(0, dtype=np.uint8)
            for k in range(length):
                out[op + k] = src[ip + k]
            ip += length
            op += length
        else:  # back reference
            length = ctrl >> 5
            ref = op - ((ctrl & 0x1F) << 8) - 1
            if length == 7:
                if ip >= n:
                    return np.zeros(0, dtype=np.uint8)
                length += int(src[ip])
                ip += 1
            if ip >= n:
                return np.zeros(0, dtype=np.uint8)
            ref -= int(src[ip])
            ip += 1
            length += 2
            if ref < 0 or op + length > out_len:
                return np.zeros(0, dtype=np.uint8)
            for k in range(length):  # byte by byte: the copy may overlap itself
                out[op + k] = out[ref + k]
            op += length
    if op != out_len:
        return np.zeros(0, dtype=np.uint8)
    return out


def _parse_header(path: str, blob: bytes) -> tuple[dict[str, list[str]], int]:
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = blob.find(b"\n", pos)
        if end < 0:
            raise CloudFormatError(path, "header ends before its DATA line")
        raw = blob[pos:end]
        pos = end + 1
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError as err:
            raise CloudFormatError(path, "header is not ASCII text (not a PCD file?)") from err
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        if key not in _HEADER_KEYS:
            raise CloudFormatError(path, f"unknown header line {line[:40]!r} (not a PCD file?)")
        header[key] = values
        if key == "DATA":
            return header, pos


def read_pcd(path: str | Path) -> CloudFile:
    """Read the x, y, z fields of a PCD file (ascii, binary or binary_compressed)."""
    p = str(path)
    try:
        blob = Path(path).read_bytes()
    except OSError as err:
        raise CloudFormatError(p, f"cannot read file: {err.strerror or err}") from err
    header, offset = _parse_header(p, blob)
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if key not in header:
            raise CloudFormatError(p, f"header has no {key} line")
    fields = header["FIELDS"]
    n_fields = len(fields)
    counts = header.get("COUNT", ["1"] * n_fields)
    if not (len(header["SIZE"]) == len(header["TYPE"]) == len(counts) == n_fields):
        raise CloudFormatError(p, "FIELDS, SIZE, TYPE and COUNT have different lengths")
    try:
        sizes = [int(s) for s in header["SIZE"]]
        counts_i = [int(c) for c in counts]
        if "POINTS" in header:
            n = int(header["POINTS"][0])
        else:
            n = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
        viewpoint = tuple(float(v) for v in header.get("VIEWPOINT", [str(v) for v in _DEFAULT_VIEWPOINT]))
    except (ValueError, IndexError) as err:
        raise CloudFormatError(p, f"bad number in header: {err}") from err
    if n < 0 or any(c < 1 for c in counts_i) or len(viewpoint) != 7:
        raise CloudFormatError(p, "POINTS, COUNT or VIEWPOINT out of range")
    dtypes = []
    for name, t, s, c in zip(fields, header["TYPE"], sizes, counts_i, strict=True):
        code = _TYPES.get((t.upper(), s))
        if code is None:
            raise CloudFormatError(p, f"field {name!r} has unsupported TYPE {t} SIZE {s}")
        dtypes.append((name, code, c))
    for axis in ("x", "y", "z"):
        if axis not in fields:
            raise CloudFormatError(p, f"no {axis!r} field (fields: {' '.join(fields)})")
    # Fields like "_" padding may repeat; give them unique names for the structured dtype.
    names = [f"{name}__{k}" if fields.count(name) > 1 else name for k, (name, _, _) in enumerate(dtypes)]
    row = np.dtype([(nm, code, (c,)) if c > 1 else (nm, code) for nm, (_, code, c) in zip(names, dtypes,
                                                                                           strict=True)])
    kind = header["DATA"][0].lower() if header["DATA"] else ""
    body = blob[offset:]
    if kind == "ascii":
        try:
            values = np.array(body.split(), dtype=np.float64)
        except ValueError as err:
            raise CloudFormatError(p, f"ascii data holds a non-number: {err}") from err
        per_row = sum(counts_i)
        if values.size != n * per_row:
            raise CloudFormatError(p, f"ascii data has {values.size} values, header says {n} x {per_row}")
        table = values.reshape(n, per_row)
        starts = np.cumsum([0, *counts_i])
        cols = {name: table[:, starts[k]] for k, name in enumerate(fields)}
    elif kind == "binary":
        need = n * row.itemsize
        if len(body) < need:
            raise CloudFormatError(p, f"binary data is {len(body)} bytes, header says {n} x {row.itemsize}")
        rec = np.frombuffer(body, dtype=row, count=n)
        cols = {name: np.asarray(rec[name], dtype=np.float64).reshape(n, -1)[:, 0] for name in ("x", "y", "z")}
    elif kind == "binary_compressed":
        if len(body) < 8:
            raise CloudFormatError(p, "binary_compressed data has no size words")
        comp, raw = struct.unpack("<II", body[:8])
        if raw != n * row.itemsize or len(body) < 8 + comp:
            raise CloudFormatError(p, f"binary_compressed sizes do not match the header ({comp}, {raw})")
        data = _lzf_decompress(np.frombuffer(body[8:8 + comp], dtype=np.uint8), raw) if raw else np.zeros(0, np.uint8)
        if data.size != raw:
            raise CloudFormatError(p, "binary_compressed data is corrupt (LZF)")
        cols = {}
        start = 0
        for name, (_, code, c) in zip(names, dtypes, strict=True):
            dt = np.dtype(code)
            width = n * c * dt.itemsize
            if name in ("x", "y", "z"):
                cols[name] = np.frombuffer(data[start:start + width].tobytes(), dtype=dt).reshape(n, c)[:, 0] \
                    .astype(np.float64)
            start += width
    else:
        raise CloudFormatError(p, f"unknown DATA kind {kind!r} (ascii, binary or binary_compressed)")
    points = np.ascontiguousarray(np.stack([cols["x"], cols["y"], cols["z"]], axis=1), dtype=np.float64)
    vp = None if viewpoint == _DEFAULT_VIEWPOINT else (viewpoint[0], viewpoint[1], viewpoint[2])
    return CloudFile(points, vp)


def write_pcd(path: str | Path, points_m: FloatArray, binary: bool = True,
              viewpoint_xyz_m: tuple[float, float, float] | None = None) -> None:
    """Write x, y, z as a PCD v0.7 file (float32; ``binary`` or ``ascii`` data)."""
    pts = np.asarray(points_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise CloudFormatError(str(path), f"points must be N x 3 (got shape {pts.shape})")
    n = pts.shape[0]
    vp = _DEFAULT_VIEWPOINT if viewpoint_xyz_m is None else (*viewpoint_xyz_m, 1.0, 0.0, 0.0, 0.0)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format\n"
        "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT {' '.join(repr(float(v)) for v in vp)}\nPOINTS {n}\n"
        f"DATA {'binary' if binary else 'ascii'}\n"
    )
    if binary:
        body = pts.astype("<f4").tobytes()
    else:
        body = "".join(f"{x:.6g} {y:.6g} {z:.6g}\n" for x, y, z in pts.astype(np.float32).tolist()).encode()
    try:
        Path(path).write_bytes(header.encode("ascii") + body)
    except OSError as err:
        raise CloudFormatError(str(path), f"cannot write file: {err.strerror or err}") from err


def read_cloud(path: str | Path) -> CloudFile:
    """A cloud from a ``.pcd`` file or a ``.npy`` N x 3 array (metres, z up)."""
    p = str(path)
    if p.lower().endswith(".npy"):
        try:
            arr = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise CloudFormatError(p, f"cannot read as .npy: {err}") from err
        if arr.ndim != 2 or arr.shape[1] != 3 or not np.issubdtype(arr.dtype, np.number):
            raise CloudFormatError(p, f"a .npy cloud is an N x 3 numeric array (got {arr.dtype} {arr.shape})")
        return CloudFile(np.ascontiguousarray(arr, dtype=np.float64), None)
    if p.lower().endswith(".pcd"):
        return read_pcd(p)
    raise CloudFormatError(p, "unknown cloud file type (expected .pcd or .npy)")
