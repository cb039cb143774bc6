"""Occupancy grids from detections (thesis section 4.2): 50 mm cells, walls pre-marked convex.

"The confines of the operational environment are predefined in the occupancy grid as convex
obstacles": the arena grid starts with a ring of CONVEX cells (at least one cell, and every
cell a wall face cuts) along the walls and FREE inside. Each obstacle's footprint is then
marked CONVEX (rocks) or CONCAVE (craters), with the crater depth kept in ``depth_m`` for the
planner's traversal tiers. A rock seen from
one side shows only its front; its reported size around its estimated centre is marked too, so
the hidden back half is not left free (and likewise the hidden near half of a crater).
"""

from __future__ import annotations

import math

import numpy as np

from marted.arena import ArenaMap
from marted.messages import Cell, FloatArray, OccupancyGrid
from marted.perception.result import Detection, PerceptionError


def arena_grid(arena: ArenaMap, resolution_m: float, wall_thickness_m: float = 0.05) -> OccupancyGrid:
    """The arena floor FREE, a ring of CONVEX cells for the walls (at least one cell wide)."""
    if not resolution_m > 0:
        raise PerceptionError(f"grid resolution must be positive (got {resolution_m})")
    border = max(resolution_m, wall_thickness_m)
    cells_border = math.ceil(border / resolution_m - 1e-9)
    ox = oy = -cells_border * resolution_m
    cols = math.ceil(arena.length_m / resolution_m - 1e-9) + 2 * cells_border
    rows = math.ceil(arena.width_m / resolution_m - 1e-9) + 2 * cells_border
    cells = np.full((rows, cols), Cell.CONVEX, dtype=np.uint8)
    # A cell is floor only when it lies wholly inside the inner faces of the walls: a cell the
    # wall face cuts is wall (the planner must not put the rover's edge into it).
    eps = 1e-9
    x0 = ox + np.arange(cols) * resolution_m
    y0 = oy + np.arange(rows) * resolution_m
    in_x = (x0 >= -eps) & (x0 + resolution_m <= arena.length_m + eps)
    in_y = (y0 >= -eps) & (y0 + resolution_m <= arena.width_m + eps)
    inside = in_y[:, None] & in_x[None, :]
    cells[inside] = Cell.FREE
    return OccupancyGrid(ox, oy, resolution_m, cells, np.full((rows, cols), np.nan))


def cloud_grid(points_xy_m: FloatArray, resolution_m: float, margin_m: float = 0.25) -> OccupancyGrid:
    """An all-FREE grid covering the x/y extent of some points (no walls known)."""
    if points_xy_m.shape[0] == 0:
        raise PerceptionError("a grid over a cloud needs at least one point")
    lo = np.floor((points_xy_m.min(axis=0) - margin_m) / resolution_m) * resolution_m
    hi = points_xy_m.max(axis=0) + margin_m
    cols = math.ceil((hi[0] - lo[0]) / resolution_m)
    rows = math.ceil((hi[1] - lo[1]) / resolution_m)
    return OccupancyGrid(float(lo[0]), float(lo[1]), resolution_m, np.full((rows, cols), Cell.FREE, np.uint8),
                         np.full((rows, cols), np.nan))


def mark_detection(base: OccupancyGrid, detection: Detection) -> OccupancyGrid:
    """A copy of ``base`` with every obstacle of ``detection`` marked.

    Rocks are CONVEX and craters CONCAVE over their footprint and over a disc of their size at
    their centre; craters get ``depth_m``. A CONVEX cell (wall or rock) is
    never turned CONCAVE: the stricter class wins. Hidden ground that should have been in view
    (``detection.unknown_xy_m``) turns FREE cells UNKNOWN.
    """
    cells = base.cells.copy()
    depth = np.full(cells.shape, np.nan) if base.depth_m is None else base.depth_m.copy()
    rows, cols = cells.shape
    res = base.resolution_m

    def to_rc(xy: FloatArray) -> tuple[np.ndarray, np.ndarray]:
        c = np.floor((xy[:, 0] - base.origin_x_m) / res).astype(np.int64)
        r = np.floor((xy[:, 1] - base.origin_y_m) / res).astype(np.int64)
        ok = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
        return r[ok], c[ok]

    # Hidden ground first: an obstacle found later always wins over "not seen".
    ur, uc = to_rc(detection.unknown_xy_m)
    free = cells[ur, uc] == Cell.FREE
    cells[ur[free], uc[free]] = Cell.UNKNOWN
    def disc(x_m: float, y_m: float, radius_m: float) -> tuple[np.ndarray, np.ndarray]:
        n = max(1, math.ceil(radius_m / res))
        g = np.arange(-n, n + 1) * res
        gx, gy = np.meshgrid(g, g)
        inside = np.hypot(gx, gy) <= radius_m + 0.5 * res
        return to_rc(np.stack([x_m + gx[inside], y_m + gy[inside]], axis=1))

    for obstacle, footprint in zip(detection.obstacles, detection.footprints_xy_m, strict=True):
        r, c = to_rc(footprint)
        dr, dc = disc(obstacle.x_m, obstacle.y_m, obstacle.size_m / 2.0)
        if obstacle.kind == "rock":
            cells[r, c] = Cell.CONVEX
            cells[dr, dc] = Cell.CONVEX
        else:
            # Seen at grazing incidence a crater shows its far half: its disc covers the rest.
            r = np.concatenate([r, dr])
            c = np.concatenate([c, dc])
            keep = cells[r, c] != Cell.CONVEX
            cells[r[keep], c[keep]] = Cell.CONCAVE
            d = depth[r[keep], c[keep]]
            depth[r[keep], c[keep]] = np.fmax(d, obstacle.height_m)
    return OccupancyGrid(base.origin_x_m, base.origin_y_m, res, cells, depth, base.t_s)


class MapFusion:
    """The rover's map over a mission: every sweep fused in, the nearest view of a cell wins.

    :func:`mark_detection` alone only ever adds: a false crater from one sweep, or a crater
    marked larger from afar than it is, would stay in the map for the rest of the run and
    close the narrow ways the rover needs to turn in. Range matters for a low sensor: the
    returns thin out and graze the ground with distance (thesis 4.3: detection falls from
    0.5 m to 2.5 m), so a cell keeps the class its nearest view gave it. Per cell the fusion
    keeps the range of the view its class came from; a later sweep sets the class of the cells
    it observes (obstacles and hidden ground it marks, ground it sees plainly:
    ``Detection.ground_xy_m``) where it looks from no farther than that range plus
    ``slack_m``. An obstacle needs no closer view to be added to ground seen from afar, only
    to ground seen from nearer, and hidden ground never overrides ground seen before: losing
    sight of a cell says nothing new about it. The walls of the base grid never change.
    """

    def __init__(self, base: OccupancyGrid, slack_m: float = 0.3) -> None:
        if not slack_m >= 0:
            raise PerceptionError(f"fusion slack must be >= 0 m (got {slack_m})")
        self.base = base
        self.slack_m = slack_m
        self.fixed = base.cells != Cell.FREE
        self.range_m = np.full(base.cells.shape, np.inf)
        self.grid = base
        rows, cols = base.cells.shape
        res = base.resolution_m
        self._cx = base.origin_x_m + (np.arange(cols) + 0.5) * res
        self._cy = base.origin_y_m + (np.arange(rows) + 0.5) * res

    def add(self, detection: Detection) -> OccupancyGrid:
        """Fuse one sweep's detection; returns (and keeps as ``grid``) the new map."""
        base = self.base
        # This sweep alone, on the bare arena: what it says about each cell it observed.
        alone = mark_detection(base, detection)
        assert alone.depth_m is not None and self.grid.depth_m is not None
        marked = (alone.cells != Cell.FREE) & ~self.fixed
        seen = np.zeros(base.cells.shape, dtype=bool)
        rows, cols = base.cells.shape
        g = detection.ground_xy_m
        if g.shape[0]:
            c = np.floor((g[:, 0] - base.origin_x_m) / base.resolution_m).astype(np.int64)
            r = np.floor((g[:, 1] - base.origin_y_m) / base.resolution_m).astype(np.int64)
            ok = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
            seen[r[ok], c[ok]] = True
        seen &= ~marked & ~self.fixed
        sx, sy = detection.sensor_xyz_m[0], detection.sensor_xyz_m[1]
        view_m = np.hypot(self._cx[None, :] - sx, self._cy[:, None] - sy)
        closer = view_m <= self.range_m + self.slack_m
        cells = self.grid.cells.copy()
        depth = self.grid.depth_m.copy()
        hidden = alone.cells == Cell.UNKNOWN
        obstacle = marked & ~hidden
        # Obstacles: over anything not seen nearer (never seen: range infinite). Among obstacles
        # the stricter class stays, as in mark_detection: a rock's cell never turns crater.
        set_obstacle = obstacle & closer & ~((cells == Cell.CONVEX) & (alone.cells == Cell.CONCAVE))
        # Hidden ground: only where nothing was ever seen.
        set_hidden = hidden & np.isinf(self.range_m) & (cells == Cell.FREE)
        set_ground = seen & closer
        cells[set_ground] = Cell.FREE
        depth[set_ground] = np.nan
        self.range_m[set_ground] = view_m[set_ground]
        cells[set_hidden] = Cell.UNKNOWN
        cells[set_obstacle] = alone.cells[set_obstacle]
        depth[set_obstacle] = alone.depth_m[set_obstacle]
        self.range_m[set_obstacle] = view_m[set_obstacle]
        self.grid = OccupancyGrid(base.origin_x_m, base.origin_y_m, base.resolution_m, cells, depth, base.t_s)
        return self.grid
