"""binary_compressed PCD clouds through liblzf: real compressor output read back exactly, corrupt
and lying LZF blocks refused with the reason."""

from __future__ import annotations

import struct
import tempfile
from pathlib import Path

import lzf
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from marted.io.pcd import CloudFormatError, read_pcd

HEAD = ("VERSION 0.7\nFIELDS x y z intensity normal\nSIZE 4 4 4 2 4\nTYPE F F F U F\nCOUNT 1 1 1 1 2\n"
        "WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary_compressed\n")


def _columns(n: int, seed: int) -> tuple[np.ndarray, bytes]:
    """(x y z, the raw column-major block PCL compresses): centimetre grid values, so runs repeat."""
    rng = np.random.default_rng(seed)
    xyz = np.round(rng.uniform(-3.0, 3.0, (n, 3)), 2).astype("<f4")
    intensity = rng.integers(0, 4000, n).astype("<u2")
    normal = np.tile(np.array([0.0, 1.0], dtype="<f4"), (n, 1))
    raw = xyz[:, 0].tobytes() + xyz[:, 1].tobytes() + xyz[:, 2].tobytes() + intensity.tobytes() + normal.tobytes()
    return xyz, raw


def _file(path: Path, n: int, comp: bytes, raw_len: int) -> Path:
    path.write_bytes(HEAD.format(n=n).encode() + struct.pack("<II", len(comp), raw_len) + comp)
    return path


@pytest.mark.parametrize(("n", "seed"), [(1, 0), (1000, 1), (20_000, 2)])
def test_liblzf_output_reads_back_exactly(tmp_path: Path, n: int, seed: int) -> None:
    xyz, raw = _columns(n, seed)
    comp = lzf.compress(raw)
    if comp is None:  # liblzf stores nothing it cannot shrink; PCL then writes a literal-only block
        comp = b"".join(bytes([len(raw[i:i + 32]) - 1]) + raw[i:i + 32] for i in range(0, len(raw), 32))
    cloud = read_pcd(_file(tmp_path / "c.pcd", n, comp, len(raw)))
    assert cloud.points_m.shape == (n, 3)
    assert np.array_equal(cloud.points_m, xyz.astype(np.float64))


def test_an_empty_compressed_cloud(tmp_path: Path) -> None:
    assert read_pcd(_file(tmp_path / "e.pcd", 0, b"", 0)).points_m.shape == (0, 3)


CORRUPT = r"binary_compressed data is corrupt \(LZF: error in compressed data\)"


@pytest.mark.parametrize(("mangle", "message"), [
    # A back reference before the start of the output.
    (lambda c: b"\x20\xff" + c, CORRUPT),
    # A literal run of 32 bytes with 20 left in the block.
    (lambda c: b"\x1f" + b"a" * 32 + b"\x1f" + b"a" * 20, CORRUPT),
    # The block ends early: fewer bytes than the header says.
    (lambda c: c[:len(c) // 2], r"binary_compressed data is corrupt \(LZF (gives \d+ bytes, header says \d+|: error)"),
    # More data than the header says: liblzf stops at the limit.
    (lambda c: c + b"\x00A", r"binary_compressed data is corrupt \(LZF gives more bytes, header says \d+\)"),
])
def test_corrupt_blocks_are_refused(tmp_path: Path, mangle: object, message: str) -> None:
    _, raw = _columns(200, 3)
    comp = mangle(lzf.compress(raw))  # type: ignore[operator]
    with pytest.raises(CloudFormatError, match=message):
        read_pcd(_file(tmp_path / "bad.pcd", 200, comp, len(raw)))


def test_a_block_claiming_more_than_lzf_can_expand_is_refused_before_decoding(tmp_path: Path) -> None:
    n = 100_000
    # 16 compressed bytes said to hold 3.2 MB: above what LZF's 264-from-3 references allow at 100:1.
    path = _file(tmp_path / "bomb.pcd", n, b"\x00" * 16, n * 22)
    with pytest.raises(CloudFormatError, match=r"binary_compressed sizes do not match the header \(16, 2200000\)"):
        read_pcd(path)


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_mutated_blocks_give_the_cloud_or_a_cloud_format_error(data: st.DataObject) -> None:
    _, raw = _columns(64, 4)
    comp = bytearray(lzf.compress(raw))
    for _ in range(data.draw(st.integers(1, 4))):
        comp[data.draw(st.integers(0, len(comp) - 1))] = data.draw(st.integers(0, 255))
    with tempfile.TemporaryDirectory() as tmp:
        path = _file(Path(tmp) / "m.pcd", 64, bytes(comp), len(raw))
        try:
            points = read_pcd(path).points_m
        except CloudFormatError as err:
            assert "binary_compressed data is corrupt" in str(err)
        else:
            assert points.shape == (64, 3)
