"""The default detector's parameters: one frozen object built from ``PerceptionConfig``.

The configured thresholds (thesis section 4.3 and the cues of :mod:`marted.perception.detect`)
plus the geometric constants of the stages, named once here instead of as literals in calls.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from marted.config import PerceptionConfig

# Beam walk under the ground (void cells): stop within this of the ground, at most this far.
VOID_MARGIN_M = 0.02
VOID_MAX_WALK_M = 1.0
# Hidden ground: gaps of ground returns looked for from this range on, at most this long.
GAP_MIN_RANGE_M = 0.3
GAP_MAX_M = 0.6
# Rim shadows: a jump must start this far from the sensor at least; a jump within this of a
# crater already seen is its far rim's shadow.
RIM_NEAR_M = 0.3
FAR_RIM_M = 0.2
# Shadow walk toward the sensor from crater cells, at most this far.
SHADOW_WALK_M = 0.5
# Bearing sectors of the sweep footprint (:func:`marted.perception.shadows.nearest_by_bearing`).
BEARING_BINS = 720
# Ground refit: blocks this far below the first ground surface are left out of the second (a
# crater only lowers the returns; its far wall's tops, 1-3 cm down, otherwise pull the ground
# toward them and hide the crater from the far-wall cue). About 4x the fit's 2 mm RMS.
GROUND_LOW_REJECT_M = 0.008
# The near edge of the data: a return this close to the nearest one of its bearing sector, where
# that is at most NEAR_EDGE_RANGE_M from the sensor (the sweep's lowest lines). The ground there
# is fitted from one side only: on ground falling toward the sensor it sat 15-30 mm above the
# truth (a shallow crater's seen depth). A crater that near is seen from 35-40 deg above, deep
# into its bowl, so such a return counts as below the ground only at NEAR_EDGE_DEPTH_FACTOR x
# crater_min_depth_m (at 2.0, 50 mm craters centred at the edge were lost in 3 of 6 sweeps).
NEAR_EDGE_M = 0.1
NEAR_EDGE_RANGE_M = 1.0
NEAR_EDGE_DEPTH_FACTOR = 1.5
# Cells this close to the region's edge touch it (a wall's foot).
REGION_EDGE_M = 0.15


class RimParams(NamedTuple):
    """Thresholds of the rim-shadow kernel (a NamedTuple: numba takes it as one argument)."""

    min_gap_m: float
    max_gap_m: float
    min_rim_m: float
    max_rim_m: float
    min_prominence_m: float
    min_step_m: float
    near_m: float
    far_m: float
    crater_thr_m: float
    far_rim_m: float


@dataclass(frozen=True, slots=True)
class DetectParams:
    """Everything :func:`marted.perception.detect.detect_default` reads from the configuration."""

    cell_m: float
    block_cells: int
    max_range_m: float
    flat_cell_spread_m: float
    ground_window_m: float
    ground_inlier_m: float
    ground_tolerance_m: float
    rock_min_height_m: float
    crater_min_depth_m: float
    min_cluster_points: int
    crater_rock_clearance_m: float
    crater_max_range_m: float
    shadow_min_gap_m: float
    shadow_max_range_m: float
    bowl_edge_depth_m: float
    bowl_edge_cells: int
    bowl_edge_fraction: float
    bowl_max_area_m2: float
    far_wall_min_points: int
    far_wall_min_range_m: float
    far_wall_min_mean_depth_m: float
    far_wall_max_area_m2: float
    rim_shadow_cue: bool
    rim_min_lines: int
    hidden_max_bearing_deg: float
    hidden_crater_depth_m: float
    ground_low_reject_m: float
    rim: RimParams

    @property
    def block_m(self) -> float:
        return self.block_cells * self.cell_m

    @classmethod
    def from_config(cls, pc: PerceptionConfig) -> DetectParams:
        cell = pc.grid_resolution_m
        return cls(
            cell_m=cell,
            block_cells=max(1, round(pc.ground_block_m / cell)),
            max_range_m=pc.max_range_m,
            flat_cell_spread_m=pc.flat_cell_spread_m,
            ground_window_m=pc.ground_window_m,
            ground_inlier_m=pc.ground_inlier_m,
            ground_tolerance_m=pc.ground_tolerance_m,
            rock_min_height_m=pc.rock_min_height_m,
            crater_min_depth_m=pc.crater_min_depth_m,
            min_cluster_points=pc.min_cluster_points,
            crater_rock_clearance_m=pc.crater_rock_clearance_m,
            crater_max_range_m=pc.crater_max_range_m,
            shadow_min_gap_m=pc.shadow_min_gap_m,
            shadow_max_range_m=pc.shadow_max_range_m,
            bowl_edge_depth_m=pc.bowl_edge_depth_m,
            bowl_edge_cells=pc.bowl_edge_cells,
            bowl_edge_fraction=pc.bowl_edge_fraction,
            bowl_max_area_m2=pc.bowl_max_area_m2,
            far_wall_min_points=pc.far_wall_min_points,
            far_wall_min_range_m=pc.far_wall_min_range_m,
            far_wall_min_mean_depth_m=pc.far_wall_min_mean_depth_m,
            far_wall_max_area_m2=pc.far_wall_max_area_m2,
            rim_shadow_cue=pc.rim_shadow_cue,
            rim_min_lines=pc.rim_min_lines,
            hidden_max_bearing_deg=pc.hidden_max_bearing_deg,
            hidden_crater_depth_m=pc.hidden_crater_depth_m,
            ground_low_reject_m=GROUND_LOW_REJECT_M,
            rim=RimParams(pc.rim_shadow_min_gap_m, pc.rim_shadow_max_gap_m, pc.rim_min_height_m,
                          pc.rock_min_height_m, pc.rim_min_prominence_m, pc.rim_step_min_m, RIM_NEAR_M,
                          pc.shadow_max_range_m, pc.crater_min_depth_m, FAR_RIM_M),
        )
