"""The simulated arena: terrain heightmap, rocks, craters, walls, the bin and unmapped boxes.

Everything is in the arena frame (see :mod:`marted.messages`). The terrain is a node grid of
``sim.terrain.cell_m`` spacing over the arena floor, read back by bilinear interpolation
(:meth:`World.height_at`), so the LIDAR ray caster (:mod:`marted.sim.raycast`) and the rover
body see exactly the same surface. Solid things (walls with their thickness and height, the
collection bin, unmapped pillars) are axis-aligned boxes, built from the same
:class:`~marted.config.ArenaConfig` numbers as the a priori :class:`~marted.arena.ArenaMap`.

The model in full, with what it leaves out: ``docs/simulator.md``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from marted.arena import ArenaMap
from marted.config import Config, ConfigError
from marted.errors import BadInput

if TYPE_CHECKING:
    from marted.sim.raycast import Scene

FloatArray = npt.NDArray[np.float64]

# Boxes reach this far below z = 0 so an undulating floor never opens a gap under a wall.
_BOX_FLOOR_M = -1.0


class WorldError(BadInput):
    """A world that cannot be built (obstacles that do not fit, a gap off its wall)."""


@dataclass(frozen=True, slots=True)
class Rock:
    """A convex obstacle: centre, footprint diameter and height above the local ground."""

    x_m: float
    y_m: float
    diameter_m: float
    height_m: float


@dataclass(frozen=True, slots=True)
class Crater:
    """A concave obstacle: centre, rim diameter and depth below the local ground."""

    x_m: float
    y_m: float
    diameter_m: float
    depth_m: float


@dataclass(frozen=True, slots=True)
class SolidBox:
    """An axis-aligned solid in the arena frame; ``name`` says what it is (``wall:left``, ``bin``...)."""

    name: str
    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float
    z_min_m: float
    z_max_m: float

    def as_row(self) -> tuple[float, float, float, float, float, float]:
        return (self.x_min_m, self.x_max_m, self.y_min_m, self.y_max_m, self.z_min_m, self.z_max_m)


def _check_obstacle(kind: str, x_m: float, y_m: float, diameter_m: float, size_m: float) -> None:
    values = (x_m, y_m, diameter_m, size_m)
    if not all(math.isfinite(v) for v in values):
        raise WorldError(f"{kind} needs finite numbers (got {values})")
    if diameter_m <= 0 or size_m <= 0:
        raise WorldError(f"{kind} needs a positive diameter and height/depth (got {diameter_m}, {size_m})")


def wall_boxes(config: Config) -> tuple[SolidBox, ...]:
    """The four walls as boxes outside the inner faces, with ``sim.entrance_gap`` cut out."""
    a = config.arena
    L, W, t, h = a.length_m, a.width_m, a.wall_thickness_m, a.wall_height_m
    # (name, along-axis span of the whole wall, across-axis span, axis the wall runs along)
    walls = {
        "right": ((-t, L + t), (-t, 0.0), "x"),
        "left": ((-t, L + t), (W, W + t), "x"),
        "start": ((-t, W + t), (-t, 0.0), "y"),
        "far": ((-t, W + t), (L, L + t), "y"),
    }
    gap_wall, gap_start, gap_len = config.sim.entrance_gap
    if gap_wall != "none":
        wall_len = L if walls[gap_wall][2] == "x" else W
        if gap_len <= 0 or gap_start + gap_len > wall_len:
            raise ConfigError("<config>", [
                f"sim.entrance_gap: gap {gap_start} + {gap_len} m must have a positive length and "
                f"lie on the {gap_wall} wall (0 to {wall_len} m)"])
    boxes = []
    for name in ("right", "far", "left", "start"):
        (lo, hi), (c0, c1), axis = walls[name]
        spans = [(lo, hi)]
        if name == gap_wall:
            spans = [(lo, gap_start), (gap_start + gap_len, hi)]
        for s0, s1 in spans:
            if s1 - s0 <= 1e-9:
                continue
            if axis == "x":
                boxes.append(SolidBox(f"wall:{name}", s0, s1, c0, c1, _BOX_FLOOR_M, h))
            else:
                boxes.append(SolidBox(f"wall:{name}", c0, c1, s0, s1, _BOX_FLOOR_M, h))
    return tuple(boxes)


class World:
    """The simulated arena. Treat as immutable: ``with_obstacles`` returns a new world.

    ``heights_m[j, i]`` is the floor height at node ``(x = i * cell_m, y = j * cell_m)``.
    """

    def __init__(self, config: Config, heights_m: FloatArray, rocks: Sequence[Rock] = (),
                 craters: Sequence[Crater] = (), seed: int = 0) -> None:
        nx, ny = _grid_shape(config)
        if heights_m.shape != (ny + 1, nx + 1):
            raise WorldError(f"heightmap must have shape {(ny + 1, nx + 1)} (got {heights_m.shape})")
        if not np.all(np.isfinite(heights_m)):
            raise WorldError("heightmap holds non-finite heights")
        self.config = config
        self.arena = ArenaMap.from_config(config.arena)
        self.cell_m = float(config.sim.terrain.cell_m)
        self.heights_m: FloatArray = np.ascontiguousarray(heights_m, dtype=np.float64)
        self.heights_m.flags.writeable = False
        self.rocks: tuple[Rock, ...] = tuple(rocks)
        self.craters: tuple[Crater, ...] = tuple(craters)
        self.seed = int(seed)
        b = config.arena.bin
        pillars = tuple(SolidBox(f"unmapped:{k}", u.x_min_m, u.x_max_m, u.y_min_m, u.y_max_m, _BOX_FLOOR_M,
                                 u.height_m) for k, u in enumerate(config.sim.unmapped_boxes))
        self.boxes: tuple[SolidBox, ...] = (
            *wall_boxes(config),
            SolidBox("bin", b.x_min_m, b.x_max_m, b.y_min_m, b.y_max_m, _BOX_FLOOR_M, b.height_m),
            *pillars,
        )
        self._scene: Scene | None = None

    # -- construction ----------------------------------------------------------------------

    @classmethod
    def flat(cls, config: Config) -> World:
        """z = 0 everywhere, no obstacles."""
        nx, ny = _grid_shape(config)
        return cls(config, np.zeros((ny + 1, nx + 1)), seed=config.sim.seed)

    @classmethod
    def plane(cls, config: Config, roll_rad: float, pitch_rad: float) -> World:
        """A tilted plane, height 0 at the arena centre.

        Its normal is the body z axis of a rover with this roll and pitch and yaw 0, i.e.
        ``Ry(pitch) @ Rx(roll) @ e_z = (sin p cos r, -sin r, cos p cos r)``; solving
        ``n . (x - c) = 0`` for z gives ``z = -tan(p) (x - cx) + tan(r) / cos(p) (y - cy)``.
        """
        if not (math.isfinite(roll_rad) and math.isfinite(pitch_rad)) or max(abs(roll_rad), abs(pitch_rad)) >= 1.2:
            raise WorldError(f"plane needs finite roll/pitch below 1.2 rad (got {roll_rad}, {pitch_rad})")
        x, y = _node_coords(config)
        cx, cy = config.arena.length_m / 2.0, config.arena.width_m / 2.0
        z = -math.tan(pitch_rad) * (x[None, :] - cx) + math.tan(roll_rad) / math.cos(pitch_rad) * (y[:, None] - cy)
        return cls(config, z, seed=config.sim.seed)

    @classmethod
    def generate(cls, config: Config, seed: int) -> World:
        """Undulated floor plus random rocks and craters in the obstacle zone (same seed, same world)."""
        rng = np.random.default_rng(seed)
        tc = config.sim.terrain
        x, y = _node_coords(config)
        heights = _undulations(x, y, rng, tc.undulation_amplitude_m, tc.undulation_wavelength_m,
                               tc.undulation_components)
        rocks, craters = _place_obstacles(config, rng)
        base = cls(config, heights, seed=seed)
        return base.with_obstacles(rocks, craters)

    def with_obstacles(self, rocks: Sequence[Rock] = (), craters: Sequence[Crater] = ()) -> World:
        """A new world with these obstacles added to the heightmap (on top of the local ground)."""
        tc = self.config.sim.terrain
        x, y = _node_coords(self.config)
        heights = self.heights_m.copy()
        for r in rocks:
            _check_obstacle("rock", r.x_m, r.y_m, r.diameter_m, r.height_m)
            _add_rock(heights, x, y, r, tc.rock_shape_exponent)
        for c in craters:
            _check_obstacle("crater", c.x_m, c.y_m, c.diameter_m, c.depth_m)
            _add_crater(heights, x, y, c, tc.crater_rim_fraction)
        return World(self.config, heights, (*self.rocks, *rocks), (*self.craters, *craters), self.seed)

    # -- queries ---------------------------------------------------------------------------

    def height_at(self, x_m: npt.ArrayLike, y_m: npt.ArrayLike) -> FloatArray | float:
        """Floor height by bilinear interpolation (vectorized); 0 outside the arena, NaN for NaN."""
        xa = np.asarray(x_m, dtype=np.float64)
        ya = np.asarray(y_m, dtype=np.float64)
        xb, yb = np.broadcast_arrays(xa, ya)
        z = _bilinear(self.heights_m, self.cell_m, self.arena.length_m, self.arena.width_m, xb, yb)
        if xa.ndim == 0 and ya.ndim == 0:
            return float(z)
        return z

    @property
    def terrain_min_m(self) -> float:
        return float(self.heights_m.min())

    @property
    def terrain_max_m(self) -> float:
        return float(self.heights_m.max())

    @property
    def scene(self) -> Scene:
        """The ray-casting scene (built once; see :class:`marted.sim.raycast.Scene`)."""
        if self._scene is None:
            from marted.sim.raycast import Scene

            self._scene = Scene.from_world(self)
        return self._scene

    def to_json(self) -> dict[str, Any]:
        a = self.arena
        return {
            "seed": self.seed,
            "frame": "arena: origin at the start/right wall corner, x toward mining, y left, z up",
            "arena": {
                "length_m": a.length_m,
                "width_m": a.width_m,
                "wall_height_m": a.wall_height_m,
                "zones": {z.name: {"x_min_m": z.x_min_m, "x_max_m": z.x_max_m}
                          for z in (a.start_zone, a.obstacle_zone, a.mining_zone)},
                "bin": {"x_min_m": a.bin.x_min_m, "x_max_m": a.bin.x_max_m,
                        "y_min_m": a.bin.y_min_m, "y_max_m": a.bin.y_max_m},
                "boxes": [{"name": b.name, "x_min_m": b.x_min_m, "x_max_m": b.x_max_m, "y_min_m": b.y_min_m,
                           "y_max_m": b.y_max_m, "z_max_m": b.z_max_m} for b in self.boxes],
            },
            "terrain": {"cell_m": self.cell_m, "min_m": round(self.terrain_min_m, 6),
                        "max_m": round(self.terrain_max_m, 6)},
            "rocks": [{"x_m": round(r.x_m, 6), "y_m": round(r.y_m, 6), "diameter_m": round(r.diameter_m, 6),
                       "height_m": round(r.height_m, 6)} for r in self.rocks],
            "craters": [{"x_m": round(c.x_m, 6), "y_m": round(c.y_m, 6), "diameter_m": round(c.diameter_m, 6),
                         "depth_m": round(c.depth_m, 6)} for c in self.craters],
        }


# ---------------------------------------------------------------------------------------------
# Heightmap pieces (pure numpy)
# ---------------------------------------------------------------------------------------------


def _grid_shape(config: Config) -> tuple[int, int]:
    """Cells along x and y; the node grid covers at least the arena floor."""
    cell = config.sim.terrain.cell_m
    nx = math.ceil(config.arena.length_m / cell - 1e-9)
    ny = math.ceil(config.arena.width_m / cell - 1e-9)
    return nx, ny


def _node_coords(config: Config) -> tuple[FloatArray, FloatArray]:
    nx, ny = _grid_shape(config)
    cell = config.sim.terrain.cell_m
    return np.arange(nx + 1, dtype=np.float64) * cell, np.arange(ny + 1, dtype=np.float64) * cell


def _bilinear(h: FloatArray, cell: float, L: float, W: float, x: FloatArray, y: FloatArray) -> FloatArray:
    ny, nx = h.shape[0] - 1, h.shape[1] - 1
    inside = (x >= 0.0) & (x <= L) & (y >= 0.0) & (y <= W)
    u = np.where(inside, x, 0.0) / cell
    v = np.where(inside, y, 0.0) / cell
    i = np.clip(np.floor(u).astype(np.int64), 0, nx - 1)
    j = np.clip(np.floor(v).astype(np.int64), 0, ny - 1)
    fu = u - i
    fv = v - j
    z = (h[j, i] * (1 - fu) * (1 - fv) + h[j, i + 1] * fu * (1 - fv)
         + h[j + 1, i] * (1 - fu) * fv + h[j + 1, i + 1] * fu * fv)
    z = np.where(inside, z, 0.0)
    return np.where(np.isnan(x) | np.isnan(y), np.nan, z)


def _undulations(x: FloatArray, y: FloatArray, rng: np.random.Generator, amplitude_m: float,
                 wavelength_m: float, components: int) -> FloatArray:
    """Sum of plane sinusoids with random direction, wavelength and phase.

    Each of the K components has amplitude ``A sqrt(1/K)``, so the field's RMS equals that of a
    single sinusoid of amplitude A (``A / sqrt(2)``): peaks of roughly 1.5 A over about a metre.
    """
    theta = rng.uniform(0.0, math.pi, components)
    lam = wavelength_m * rng.uniform(0.7, 1.4, components)
    phase = rng.uniform(0.0, 2 * math.pi, components)
    a = amplitude_m * math.sqrt(1.0 / components)
    z = np.zeros((y.size, x.size))
    for k in range(components):
        kx = 2 * math.pi / lam[k] * math.cos(theta[k])
        ky = 2 * math.pi / lam[k] * math.sin(theta[k])
        z += a * np.sin(kx * x[None, :] + ky * y[:, None] + phase[k])
    return z


def _window(x: FloatArray, y: FloatArray, cx: float, cy: float, radius_m: float) -> tuple[slice, slice]:
    i0, i1 = np.searchsorted(x, [cx - radius_m, cx + radius_m])
    j0, j1 = np.searchsorted(y, [cy - radius_m, cy + radius_m])
    return slice(int(j0), int(j1) + 1), slice(int(i0), int(i1) + 1)


def _add_rock(h: FloatArray, x: FloatArray, y: FloatArray, rock: Rock, n: float) -> None:
    R = rock.diameter_m / 2.0
    sj, si = _window(x, y, rock.x_m, rock.y_m, R)
    r = np.hypot(x[None, si] - rock.x_m, y[sj, None] - rock.y_m) / R
    bump = rock.height_m * np.power(np.clip(1.0 - np.power(np.minimum(r, 1.0), n), 0.0, 1.0), 1.0 / n)
    h[sj, si] += bump


def _add_crater(h: FloatArray, x: FloatArray, y: FloatArray, crater: Crater, rim_fraction: float) -> None:
    R = crater.diameter_m / 2.0
    rim_w = 0.15 * R  # rim half-width: a low ridge hugging the edge
    sj, si = _window(x, y, crater.x_m, crater.y_m, R + 3 * rim_w)
    r = np.hypot(x[None, si] - crater.x_m, y[sj, None] - crater.y_m)
    bowl = -crater.depth_m * np.clip(1.0 - (r / R) ** 2, 0.0, None)
    rim = rim_fraction * crater.depth_m * np.exp(-(((r - R) / rim_w) ** 2)) * (r >= R)
    h[sj, si] += bowl + rim


PASSAGE_CELL_M = 0.02
MAX_LAYOUT_DRAWS = 200
# A crater's rim ridge reaches about 1.3 R (rim half-width 0.15 R): its footprint, as a fraction
# of the diameter, for spacing and lanes.
CRATER_RIM_REACH = 0.65


def widest_passage_m(config: Config, footprints: Sequence[tuple[float, float, float]]) -> float:
    """The widest lane (to ``PASSAGE_CELL_M``) clear of the discs ``(x, y, radius)`` and the side
    walls that joins the start zone to the mining zone through the obstacle zone."""
    a = config.arena
    xs = np.arange(a.start_zone_end_m - 0.5, a.obstacle_zone_end_m + 0.5, PASSAGE_CELL_M)
    ys = np.arange(0.0, a.width_m + 1e-9, PASSAGE_CELL_M)
    gx, gy = np.meshgrid(xs, ys)
    blocked = np.zeros(gx.shape, dtype=bool)
    for x, y, r in footprints:
        blocked |= np.hypot(gx - x, gy - y) <= r
    blocked[0, :] = blocked[-1, :] = True
    clearance = ndimage.distance_transform_edt(~blocked) * PASSAGE_CELL_M
    # Lane width w passes where the cells with clearance >= w / 2 join the two ends: bisection.
    lo, hi = 0.0, a.width_m
    while hi - lo > PASSAGE_CELL_M / 2:
        mid = 0.5 * (lo + hi)
        lab, _ = ndimage.label(clearance >= mid / 2)
        left, right = set(lab[:, 0][lab[:, 0] > 0].tolist()), set(lab[:, -1][lab[:, -1] > 0].tolist())
        lo, hi = (mid, hi) if left & right else (lo, mid)
    return lo


def _place_obstacles(config: Config, rng: np.random.Generator) -> tuple[list[Rock], list[Crater]]:
    """Random layouts (see :func:`_draw_layout`) until one leaves a lane ``min_passage_m`` wide."""
    tc = config.sim.terrain
    for _ in range(MAX_LAYOUT_DRAWS):
        rocks, craters = _draw_layout(config, rng)
        if tc.min_passage_m <= 0:
            return rocks, craters
        footprints = [(r.x_m, r.y_m, r.diameter_m / 2.0) for r in rocks] + [
            (c.x_m, c.y_m, CRATER_RIM_REACH * c.diameter_m) for c in craters]
        if widest_passage_m(config, footprints) >= tc.min_passage_m:
            return rocks, craters
    raise WorldError(f"no layout of {tc.rocks} rocks and {tc.craters} craters in {MAX_LAYOUT_DRAWS} draws "
                     f"leaves a lane {tc.min_passage_m} m wide; lower sim.terrain.min_passage_m")


def _draw_layout(config: Config, rng: np.random.Generator) -> tuple[list[Rock], list[Crater]]:
    """Rejection sampling: whole footprints inside the obstacle zone, off the walls, not overlapping."""
    tc = config.sim.terrain
    a = config.arena
    x_lo, x_hi = a.start_zone_end_m, a.obstacle_zone_end_m
    placed: list[tuple[float, float, float]] = []  # (x, y, radius incl. rim)

    def place(radius_m: float, kind: str) -> tuple[float, float]:
        lo_x, hi_x = x_lo + radius_m, x_hi - radius_m
        lo_y, hi_y = tc.wall_margin_m + radius_m, a.width_m - tc.wall_margin_m - radius_m
        if lo_x > hi_x or lo_y > hi_y:
            raise WorldError(f"a {kind} of radius {radius_m:.3f} m does not fit in the obstacle zone")
        for _ in range(2000):
            px, py = float(rng.uniform(lo_x, hi_x)), float(rng.uniform(lo_y, hi_y))
            if all(math.hypot(px - qx, py - qy) >= radius_m + qr + tc.obstacle_gap_m for qx, qy, qr in placed):
                placed.append((px, py, radius_m))
                return px, py
        raise WorldError(f"cannot place {tc.rocks} rocks and {tc.craters} craters without overlap; "
                         "lower their number, size or sim.terrain.obstacle_gap_m")

    craters = []
    for _ in range(tc.craters):
        d = float(rng.uniform(*tc.crater_diameter_m))
        depth = float(rng.uniform(*tc.crater_depth_m))
        # The rim reaches about 1.3 R: keep it clear of neighbours too.
        cx, cy = place(CRATER_RIM_REACH * d, "crater")
        craters.append(Crater(cx, cy, d, depth))
    rocks = []
    for _ in range(tc.rocks):
        d = float(rng.uniform(*tc.rock_diameter_m))
        height = float(rng.uniform(*tc.rock_height_m))
        rx, ry = place(d / 2.0, "rock")
        rocks.append(Rock(rx, ry, d, height))
    return rocks, craters
