"""Writes ``tests/corpus/bad/``: files every marted reader must refuse with one clear line.

The corpus is committed; this script documents how each binary case was made and rebuilds it
(``.venv/bin/python tests/corpus/make_bad.py``). Text cases are small enough to read as they are.
"""

from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path

import numpy as np

BAD = Path(__file__).resolve().parent / "bad"
PNG = (b"\x89PNG\r\n\x1a\n" + b"\x00\x00\x00\rIHDR\x00\x00\x00\x01\x00\x00\x00\x01\x08\x00\x00\x00\x00:~\x9bU"
       + b"\x00\x00\x00\nIDATx\x9cc\xf8\x0f\x00\x00\x01\x01\x00\x18\xdd\x8d\xb0\x00\x00\x00\x00IEND\xaeB`\x82")
IMU_HEADER = "t_ms,ax_g,ay_g,az_g,gx_dps,gy_dps,gz_dps\n"


def _write(rel: str, data: bytes | str) -> None:
    path = BAD / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data.encode("utf-8") if isinstance(data, str) else data)


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def _png_chunk(kind: bytes, body: bytes) -> bytes:
    return len(body).to_bytes(4, "big") + kind + body + zlib.crc32(kind + body).to_bytes(4, "big")


def _png_bomb(side: int) -> bytes:
    """A 1-bit grey PNG ``side`` x ``side`` of zeros: a few kB on disk, side^2 pixels decoded."""
    row = b"\x00" + b"\x00" * ((side + 7) // 8)
    idat = zlib.compress(row * side, 9)
    ihdr = side.to_bytes(4, "big") * 2 + bytes([1, 0, 0, 0, 0])
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat) + _png_chunk(b"IEND", b"")


def _recording(tmp: Path) -> bytes:
    from marted.clock import ManualClock
    from marted.config import Config
    from marted.io.recorder import Recorder
    from marted.messages import DriveCommand

    clock = ManualClock(0.0)
    rec = Recorder(Config(), clock, out_dir=tmp)
    with rec:
        for k in range(3000):
            clock.advance(0.02)
            rec.drive(DriveCommand(t_s=clock.now_s(), left_m_s=0.001 * (k % 97), right_m_s=0.002 * (k % 89)))
        path = rec.path
    assert path is not None
    return path.read_bytes()


def main() -> None:
    # Configs
    _write("config/png.toml", PNG)
    _write("config/latin1.toml", "# r\xe9glage du rover\n[rover]\nlength_m = 0.9\n".encode("latin-1"))
    _write("config/unknown_key.toml", "[rover]\nlenght_m = 0.9\n")
    _write("config/wrong_type.toml", '[rover]\nlength_m = "long"\n')
    _write("config/nan.toml", "[rover]\nlength_m = nan\n")
    _write("config/huge_arena.toml", "[arena]\nlength_m = 1e308\n")
    _write("config/tiny_period.toml", "[tasks]\ngimbal_period_ms = 1e-6\n")
    _write("config/tiny_resolution.toml", "[perception]\ngrid_resolution_m = 1e-6\n")
    _write("config/truncated.toml", "[rover\nlength_m = 0.")
    _write("config/negative_seed.toml", "[sim]\nseed = -1\n")
    # IMU logs
    _write("imu/png.csv", PNG)
    _write("imu/empty.csv", "")
    _write("imu/wrong_header.csv", "time,x,y\n1,2,3\n")
    _write("imu/header_only.csv", IMU_HEADER)
    _write("imu/short.csv", IMU_HEADER + "".join(f"{16 * k},0,0,-1,0,0,0\n" for k in range(60)))
    _write("imu/backwards.csv", IMU_HEADER + "".join(f"{16 * (k if k != 40 else 5)},0,0,-1,0,0,0\n"
                                                     for k in range(400)))
    _write("imu/rejected.csv", IMU_HEADER + "".join(f"{16 * k},1e300,0,-1,0,0,0\n" for k in range(300)))
    _write("imu/nan_times.csv", IMU_HEADER + "".join("nan,0,0,-1,0,0,0\n" for _ in range(300)))
    # Scans
    _write("scan/png.csv", PNG)
    _write("scan/empty.csv", "")
    _write("scan/three_columns.csv", "1,2,3\n" * 20)
    _write("scan/short.csv", "1.0\n" * 1000)
    _write("scan/nan_angle.csv", "nan,1.0\n0,2.0\n")
    # Clouds
    _write("cloud/empty.npy", b"")
    _write("cloud/complex.npy", _npy(np.zeros((5, 3), dtype=np.complex128)))
    _write("cloud/truncated.npy", _npy(np.ones((5, 3)))[:40])
    good = _npy(np.ones((10, 3)))
    _write("cloud/corrupt_header.npy", good.replace(b"'descr'", b"'dexcr'"))
    _write("cloud/lying_shape.npy", good.replace(b"(10, 3)", b"(99, 3)"))
    buf = io.BytesIO()
    np.savez(buf, points=np.ones((4, 3)))
    _write("cloud/archive.npy", buf.getvalue())
    _write("cloud/png.pcd", PNG)
    head = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
    _write("cloud/no_points.pcd", head + "DATA ascii\n1 2 3\n")
    _write("cloud/duplicate_field.pcd", "VERSION 0.7\nFIELDS x y z x\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n"
                                        "WIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3 4\n")
    _write("cloud/truncated_binary.pcd", (head + "WIDTH 100\nHEIGHT 1\nPOINTS 100\nDATA binary\n").encode()
           + b"\x00" * 100)
    _write("cloud/huge_points.pcd", head + "WIDTH 99999999999\nHEIGHT 1\nPOINTS 99999999999\nDATA ascii\n1 2 3\n")
    _write("cloud/nan_viewpoint.pcd", head + "WIDTH 1\nHEIGHT 1\nVIEWPOINT nan 0 0 1 0 0 0\nPOINTS 1\n"
                                             "DATA ascii\n1 2 3\n")
    _write("cloud/not_a_cloud.ply", "ply\n")
    # binary_compressed: 4 points (48 raw bytes) as literal runs, the second cut short; and 8
    # compressed bytes said to hold 12 MB.
    compressed = head + "WIDTH {n}\nHEIGHT 1\nPOINTS {n}\nDATA binary_compressed\n"
    block = b"\x1f" + bytes(32) + b"\x0f" + bytes(8)
    _write("cloud/corrupt_lzf.pcd", compressed.format(n=4).encode() + struct.pack("<II", len(block), 48) + block)
    _write("cloud/lzf_bomb.pcd", compressed.format(n=1_000_000).encode() + struct.pack("<II", 8, 12_000_000)
           + bytes(8))
    # Grids (YAML + images beside them)
    yaml_head = "resolution: 0.05\norigin: [0.0, 0.0, 0.0]\n"
    classes = "marted_classes: {free: 254, convex: 0, concave: 50, unknown: 205}\n"
    pgm = b"P5\n4 3\n255\n" + bytes([254] * 12)
    _write("grid/ok.pgm", pgm)
    _write("grid/misspelt_classes.yaml", "image: ok.pgm\n" + yaml_head
           + classes.replace("marted_classes", "marted_clases"))
    _write("grid/trailing.pgm", b"P5\n4 2\n255\n" + bytes([254] * 12))  # a header digit off: 4 bytes left over
    _write("grid/trailing.yaml", "image: trailing.pgm\n" + yaml_head + classes)
    _write("grid/escape.yaml", "image: ../../../../../../etc/passwd\n" + yaml_head)
    _write("grid/device.yaml", "image: /dev/zero\n" + yaml_head)
    _write("grid/directory.yaml", "image: .\n" + yaml_head)
    _write("grid/p2_huge.pgm", "P2\n2 1\n255\n1 99999999999999999999999999\n")
    _write("grid/p2_huge.yaml", "image: p2_huge.pgm\n" + yaml_head)
    _write("grid/bomb.png", _png_bomb(8000))
    _write("grid/bomb.yaml", "image: bomb.png\n" + yaml_head)
    _write("grid/nan_resolution.yaml", "image: ok.pgm\nresolution: .nan\norigin: [0.0, 0.0, 0.0]\n")
    _write("grid/tiny_resolution.yaml", "image: ok.pgm\nresolution: 1.0e-9\norigin: [0.0, 0.0, 0.0]\n")
    _write("grid/not_a_mapping.yaml", "- just\n- a list\n")
    _write("grid/png_as_yaml.yaml", PNG)
    _write("grid/missing_image.yaml", "image: nowhere.pgm\n" + yaml_head)
    # Recordings
    _write("mcap/not_mcap.mcap", "hello\n")
    _write("mcap/empty.mcap", b"")
    _write("mcap/png.mcap", PNG)
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        data = bytearray(_recording(Path(tmp)))
    from mcap.reader import make_reader

    chunks = make_reader(io.BytesIO(bytes(data))).get_summary().chunk_indexes
    middle = chunks[len(chunks) // 2]
    # Damage the compressed records of the middle chunk; the file still ends with its footer.
    for k in range(8):
        data[middle.chunk_start_offset + middle.chunk_length - 40 + 3 * k] ^= 0x5A
    _write("mcap/corrupt_middle.mcap", bytes(data))
    # Operator keys
    _write("key/short.key", "abcd\n")


if __name__ == "__main__":
    main()
