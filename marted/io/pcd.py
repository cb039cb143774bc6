"""Point clouds on disk: the PCL PCD format (v0.7, DATA ascii / binary / binary_compressed) and .npy.

A PCD file is a text header (``VERSION FIELDS SIZE TYPE COUNT WIDTH HEIGHT VIEWPOINT POINTS
DATA``) and the data: one point a line (``ascii``), packed rows (``binary``), or an LZF block of
the fields column by column (``binary_compressed``, decoded by liblzf, ``python-neo-lzf``).
Only ``x y z`` are read back (float64 metres); ``VIEWPOINT`` gives the sensor position. Bad
files raise :class:`CloudFormatError` naming the file and the problem; nothing is guessed; files
are bounded (``MAX_CLOUD_BYTES``, ``MAX_POINTS``) and must be regular files. The header is
parsed here, not by pypcd4: it skips unknown or repeated header lines, renames ``_`` fields at
random, reads unbounded files and does not check POINTS against WIDTH x HEIGHT or the data.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import lzf
import numpy as np

from marted.errors import BadInput
from marted.messages import FloatArray

_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "<i1", ("I", 2): "<i2", ("I", 4): "<i4",
          ("I", 8): "<i8", ("U", 1): "<u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8"}
_HEADER_KEYS = ("VERSION", "FIELDS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_DEFAULT_VIEWPOINT = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
MAX_CLOUD_BYTES = 1 << 30
MAX_POINTS = 50_000_000
_MAX_COUNT = 4096
# liblzf turns 3 bytes into at most 264: a larger claimed ratio is a corrupt header.
_MAX_LZF_RATIO = 100
_NPY_MAGIC = b"\x93NUMPY"


class CloudFormatError(BadInput):
    """A cloud file that cannot be read as PCD or as an N x 3 .npy array."""

    def __init__(self, path: str, message: str) -> None:
        self.path = path
        super().__init__(f"{path}: {message}")


@dataclass(frozen=True, slots=True)
class CloudFile:
    """A cloud read from disk: N x 3 points (metres) and the sensor position if the file says it."""

    points_m: FloatArray
    viewpoint_xyz_m: tuple[float, float, float] | None


def _lzf_decompress(path: str, comp: bytes, raw: int) -> bytes:
    """``raw`` bytes from an LZF block, by liblzf (which checks every reference against its bounds)."""
    try:
        data = lzf.decompress(comp, raw)
    except ValueError as err:
        raise CloudFormatError(path, f"binary_compressed data is corrupt (LZF: {err})") from err
    if data is None or len(data) != raw:
        got = "more" if data is None else str(len(data))
        raise CloudFormatError(path, f"binary_compressed data is corrupt (LZF gives {got} bytes, "
                                     f"header says {raw})")
    return bytes(data)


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
        if key in header:
            raise CloudFormatError(path, f"header line {key} appears twice")
        if key not in _HEADER_KEYS:
            raise CloudFormatError(path, f"unknown header line {line[:40]!r} (not a PCD file?)")
        header[key] = values
        if key == "DATA":
            return header, pos


def _read_bounded(path: str) -> bytes:
    """The bytes of a regular file of at most ``MAX_CLOUD_BYTES``."""
    p = Path(path)
    try:
        if not p.is_file():
            raise CloudFormatError(path, f"cannot read file: {'not a regular file' if p.exists() else 'no such file'}")
        if p.stat().st_size > MAX_CLOUD_BYTES:
            raise CloudFormatError(path, f"larger than {MAX_CLOUD_BYTES} bytes")
        return p.read_bytes()
    except OSError as err:
        raise CloudFormatError(path, f"cannot read file: {err.strerror or err}") from err


def read_pcd(path: str | Path) -> CloudFile:
    """Read the x, y, z fields of a PCD file (ascii, binary or binary_compressed)."""
    p = str(path)
    blob = _read_bounded(p)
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
        size_n = None
        if "WIDTH" in header:
            size_n = int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
        if "POINTS" in header:
            n = int(header["POINTS"][0])
        elif size_n is not None:
            n = size_n
        else:
            raise CloudFormatError(p, "header has neither POINTS nor WIDTH: the number of points is unknown")
        viewpoint = tuple(float(v) for v in header.get("VIEWPOINT", [str(v) for v in _DEFAULT_VIEWPOINT]))
    except (ValueError, IndexError) as err:
        raise CloudFormatError(p, f"bad number in header: {err}") from err
    if size_n is not None and size_n != n:
        raise CloudFormatError(p, f"POINTS {n} differs from WIDTH x HEIGHT {size_n}")
    if not 0 <= n <= MAX_POINTS:
        raise CloudFormatError(p, f"POINTS {n} outside 0..{MAX_POINTS}")
    if any(not 1 <= c <= _MAX_COUNT for c in counts_i):
        raise CloudFormatError(p, f"COUNT outside 1..{_MAX_COUNT}")
    if len(viewpoint) != 7 or not all(np.isfinite(viewpoint)):
        raise CloudFormatError(p, "VIEWPOINT needs 7 finite numbers (tx ty tz qw qx qy qz)")
    for name in fields:
        if name != "_" and fields.count(name) > 1:
            raise CloudFormatError(p, f"field {name!r} appears twice in FIELDS")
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
        rec = np.frombuffer(body[:need], dtype=row, count=n)
        cols = {name: np.asarray(rec[name], dtype=np.float64).reshape(n, -1)[:, 0] if n else np.zeros(0)
                for name in ("x", "y", "z")}
    elif kind == "binary_compressed":
        if len(body) < 8:
            raise CloudFormatError(p, "binary_compressed data has no size words")
        comp, raw = struct.unpack("<II", body[:8])
        if raw != n * row.itemsize or len(body) < 8 + comp or raw > _MAX_LZF_RATIO * comp + 64:
            raise CloudFormatError(p, f"binary_compressed sizes do not match the header ({comp}, {raw})")
        data = _lzf_decompress(p, body[8:8 + comp], raw) if raw else b""
        cols = {}
        start = 0
        for name, (_, code, c) in zip(names, dtypes, strict=True):
            dt = np.dtype(code)
            width = n * c * dt.itemsize
            if name in ("x", "y", "z"):
                cols[name] = np.frombuffer(data[start:start + width], dtype=dt).reshape(n, c)[:, 0] \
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
        return CloudFile(read_npy(p), None)
    if p.lower().endswith(".pcd"):
        return read_pcd(p)
    raise CloudFormatError(p, "unknown cloud file type (expected .pcd or .npy)")


def read_npy(path: str) -> FloatArray:
    """An N x 3 real (integer or float) array from a ``.npy`` file; header and size are checked first."""
    import io

    from numpy.lib import format as npy_format

    blob = _read_bounded(path)
    if not blob.startswith(_NPY_MAGIC):
        kind = "an .npz archive" if blob.startswith(b"PK") else "empty" if not blob else "not a .npy file"
        raise CloudFormatError(path, f"cannot read as .npy: {kind}")
    f = io.BytesIO(blob)
    try:
        version = npy_format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = npy_format.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = npy_format.read_array_header_2_0(f)
        else:
            raise CloudFormatError(path, f"cannot read as .npy: format version {version}")
    # numpy parses the header with tokenize and ast, whose errors (TokenError, SyntaxError,
    # ValueError, ...) share no base class short of Exception; only the header is read here.
    except CloudFormatError:
        raise
    except Exception as err:
        raise CloudFormatError(path, f"cannot read as .npy: bad header ({str(err)[:80]})") from err
    if dtype.hasobject or dtype.kind not in "iuf" or dtype.fields is not None or dtype.subdtype is not None:
        raise CloudFormatError(path, f"a .npy cloud is an N x 3 array of real numbers (got dtype {dtype})")
    if len(shape) != 2 or shape[1] != 3:
        raise CloudFormatError(path, f"a .npy cloud is an N x 3 array (got shape {shape})")
    n = int(shape[0])
    data = blob[f.tell():]
    if n > MAX_POINTS or len(data) != n * 3 * dtype.itemsize:
        raise CloudFormatError(path, f"data is {len(data)} bytes, the header's shape {shape} of {dtype} "
                                     f"needs {n * 3 * dtype.itemsize}")
    arr = np.frombuffer(data, dtype=dtype).reshape((n, 3), order="F" if fortran else "C")
    return np.ascontiguousarray(arr, dtype=np.float64)
