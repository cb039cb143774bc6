"""The data of one emulated scan reply: clusters, intensities and extra echoes (UTM-30LX-EW).

A source that measures every echo (the simulator's, with its dust) hands an :class:`EchoScan`
that is sent as it is. For one that gives only distances, :func:`echo_model` is a simple physical
model, not measured sensor data: strength falls as ``cos(incidence) / r^2``, and a beam footprint
that straddles a depth edge returns a weaker second echo from the farther surface. A cluster
reports its nearest valid step (an error code when none is valid), with that step's intensity
and echoes; 2-char encodings (GS/MS) carry distances beyond 4095 mm as 4095.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .codec import (
    DMIN_MM,
    STEP_RAD,
    encode_values,
)
from .scans import MAX_ECHOES, SCAN_FORMATS, encode_multi_echo

MAX_2CHAR_MM = (1 << 12) - 1  # the most 2 chars (GS/MS) carry


# echo_model: reflected strength at 1 m, normal incidence; the range below which it saturates;
# the depth step that makes an edge; the share of the footprint an edge echo gets.
INTENSITY_AT_1M = 4000.0
INTENSITY_NEAR_M = 0.3
EDGE_MM = 300
EXTRA_ECHO_SHARE = 0.25
MAX_INTENSITY = (1 << 18) - 1  # 3 chars



def _cluster_steps(values: npt.NDArray[np.uint32], cluster: int) -> npt.NDArray[np.intp]:
    """The step each cluster reports: its nearest valid one, or its first when none is valid."""
    n = values.size
    if cluster <= 1:
        return np.arange(n, dtype=np.intp)
    groups = (n + cluster - 1) // cluster
    padded = np.full(groups * cluster, np.iinfo(np.uint32).max, dtype=np.uint32)
    padded[:n] = values
    g = padded.reshape(groups, cluster)
    masked = np.where(g >= DMIN_MM, g, np.iinfo(np.uint32).max)
    pick = np.argmin(masked, axis=1)
    pick[masked.min(axis=1) == np.iinfo(np.uint32).max] = 0
    steps: npt.NDArray[np.intp] = (np.arange(groups, dtype=np.intp) * cluster + pick).astype(np.intp)
    return steps


@dataclass(frozen=True, slots=True)
class EchoScan:
    """Every echo of every step: ``distances_mm`` and ``intensities`` of shape (steps, 3).

    Column 0 is the scan itself (error codes included, intensity 0 there); columns 1 and 2 hold
    extra echoes, 0 where a step has none. Echoes of a step are in increasing distance.
    """

    distances_mm: npt.NDArray[np.uint32]
    intensities: npt.NDArray[np.uint32]

    def echoes(self, step: int) -> int:
        return 1 + int(np.count_nonzero(self.distances_mm[step, 1:]))


def echo_model(distances_mm: npt.ArrayLike) -> EchoScan:
    """Intensities and extra echoes of one scan of 1081 (or any number of) distances in mm.

    Strength ``INTENSITY_AT_1M * cos(incidence) / r^2`` (r clamped below at 0.3 m, where the real
    receiver saturates), the incidence from the range slope along the scan on one surface:
    ``cos = r / sqrt(r^2 + (dr/dtheta)^2)``. Where a neighbouring step is at least ``EDGE_MM``
    farther, the beam footprint straddles an edge and also returns an echo from that farther
    surface, with ``EXTRA_ECHO_SHARE`` of the strength it would have at normal incidence.
    """
    d = np.asarray(distances_mm).astype(np.int64)
    n = d.size
    valid = d >= DMIN_MM
    left = np.concatenate(([0], d[:-1]))
    right = np.concatenate((d[1:], [0]))
    left_valid = np.concatenate(([False], valid[:-1])) & valid
    right_valid = np.concatenate((valid[1:], [False])) & valid
    same_l = left_valid & (np.abs(left - d) < EDGE_MM)
    same_r = right_valid & (np.abs(right - d) < EDGE_MM)
    slope_mm_rad = np.where(same_l & same_r, (right - left) / (2.0 * STEP_RAD),
                            np.where(same_r, (right - d) / STEP_RAD,
                                     np.where(same_l, (d - left) / STEP_RAD, 0.0)))
    r_mm = np.where(valid, d, 1).astype(np.float64)
    cos_inc = r_mm / np.hypot(r_mm, slope_mm_rad)

    def strength(r: npt.NDArray[np.float64], share: npt.NDArray[np.float64] | float) -> npt.NDArray[np.int64]:
        s = INTENSITY_AT_1M * share / np.maximum(r * 1e-3, INTENSITY_NEAR_M) ** 2
        out: npt.NDArray[np.int64] = np.clip(np.rint(s), 1, MAX_INTENSITY).astype(np.int64)
        return out

    far_l = left_valid & (left - d >= EDGE_MM)
    far_r = right_valid & (right - d >= EDGE_MM)
    first_extra = np.where(far_l & far_r, np.minimum(left, right), np.where(far_l, left, np.where(far_r, right, 0)))
    second_extra = np.where(far_l & far_r & (left != right), np.maximum(left, right), 0)
    echoes = np.stack([d, first_extra, second_extra], axis=1)
    strengths = np.zeros((n, MAX_ECHOES), dtype=np.int64)
    strengths[:, 0] = np.where(valid, strength(r_mm, cos_inc), 0)
    for k in (1, 2):
        col = echoes[:, k].astype(np.float64)
        strengths[:, k] = np.where(echoes[:, k] > 0, strength(np.maximum(col, 1.0), EXTRA_ECHO_SHARE), 0)
    return EchoScan(echoes.astype(np.uint32), strengths.astype(np.uint32))


def encode_scan_payload(code: str, scan: npt.ArrayLike | EchoScan, first: int, last: int, cluster: int) -> bytes:
    """The data of one scan reply of ``code`` (GD, GE, HE, MS, ...) over steps first..last.

    ``scan`` is every echo of a source that measures them (:class:`EchoScan`), or distances in
    mm whose intensities and echoes :func:`echo_model` supplies. Single-echo commands (GD/GS,
    GE, MD/MS, ME) report each step's first echo, as the multi-echo commands list it first.
    """
    fmt = SCAN_FORMATS[code]
    model = scan if isinstance(scan, EchoScan) else None
    all_d = model.distances_mm[:, 0] if model is not None else np.asarray(scan, dtype=np.uint32)
    d = all_d[first:last + 1]
    steps = _cluster_steps(d, cluster)
    if not fmt.intensity and not fmt.multi_echo:
        values = d[steps]
        if fmt.width == 2:
            values = np.minimum(values, MAX_2CHAR_MM)
        return encode_values(values, fmt.width)
    if model is None:
        model = echo_model(all_d)
    echo_mm = model.distances_mm[first:last + 1][steps]
    echo_i = model.intensities[first:last + 1][steps]
    if not fmt.multi_echo:
        return encode_values(np.stack([echo_mm[:, 0], echo_i[:, 0]], axis=1).reshape(-1), fmt.width)
    rows: list[list[int]] = []
    for k in range(echo_mm.shape[0]):
        count = 1 + int(np.count_nonzero(echo_mm[k, 1:]))
        if fmt.intensity:
            rows.append([int(v) for e in range(count) for v in (echo_mm[k, e], echo_i[k, e])])
        else:
            rows.append([int(v) for v in echo_mm[k, :count]])
    return encode_multi_echo(rows, fmt.width, fmt.values_per_echo)
