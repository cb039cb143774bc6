"""The simulated rover body: skid-steer kinematics on the terrain, attitude from the wheels.

Each physics step (:meth:`RoverBody.step`):

The model in full, with what it leaves out: ``docs/simulator.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
import numpy.typing as npt

from marted.config import RoverConfig

FloatArray = npt.NDArray[np.float64]

CollisionKind = Literal["wall", "rock", "crater"]
WHEELS = ("front-left", "front-right", "rear-left", "rear-right")


class Terrain(Protocol):
    """What the body needs from the world; ``boxes``, ``rocks``, ``craters`` are optional."""

    def height_at(self, x_m: npt.ArrayLike, y_m: npt.ArrayLike) -> FloatArray | float: ...


@dataclass(frozen=True, slots=True)
class RoverState:
    """Ground truth of the body at ``t_s`` (arena frame)."""

    t_s: float
    x_m: float
    y_m: float
    z_m: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    v_m_s: float  # ground speed along the body x axis
    omega_rad_s: float  # turn rate about the body z axis
    left_m: float  # cumulative wheel travel (what the encoders count)
    right_m: float
    left_m_s: float  # actual wheel speeds
    right_m_s: float


@dataclass(frozen=True, slots=True)
class CollisionEvent:
    t_s: float
    kind: CollisionKind
    x_m: float  # where the contact is (a wall corner, the rock, the wheel)
    y_m: float
    detail: str


def rotation_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)`` (body -> arena)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def rotation_log(R: FloatArray) -> FloatArray:
    """The rotation vector ``w`` with ``R = exp([w]x)`` (angle below pi)."""
    cos_angle = min(1.0, max(-1.0, (float(R[0, 0] + R[1, 1] + R[2, 2]) - 1.0) / 2.0))
    angle = math.acos(cos_angle)
    vee: FloatArray = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]], dtype=np.float64)
    if angle < 1e-6:
        # sin(a)/a -> 1: the skew part is the rotation vector to second order.
        return vee / 2.0
    return vee * (angle / (2.0 * math.sin(angle)))


def _wrap(angle_rad: float) -> float:
    return (angle_rad + math.pi) % (2.0 * math.pi) - math.pi


class RoverBody:
    """The rover on the terrain; advance it with :meth:`step`."""

    def __init__(self, rover: RoverConfig, terrain: Terrain, x_m: float, y_m: float, yaw_rad: float,
                 slip: float, rng: np.random.Generator, t_s: float = 0.0, slip_jitter: float = 0.0,
                 accel_filter_s: float = 0.0) -> None:
        if not all(math.isfinite(v) for v in (x_m, y_m, yaw_rad, t_s)):
            raise ValueError(f"rover start pose must be finite (got {x_m}, {y_m}, {yaw_rad} at {t_s})")
        if not 0.0 <= slip < 1.0 or not 0.0 <= slip_jitter <= 1.0:
            raise ValueError(f"slip must be in [0, 1) and slip_jitter in [0, 1] (got {slip}, {slip_jitter})")
        self.rover = rover
        self.terrain = terrain
        self._rng = rng
        self.accel_filter_s = accel_filter_s
        self.slip_jitter = slip_jitter
        # Each side's slip for this run: the regolith and tyres differ from run to run.
        side = slip * rng.uniform(0.5, 1.5, 2)
        self.slip_lr = (float(side[0]), float(side[1]))
        a, b = rover.wheelbase_m / 2.0, rover.track_m / 2.0
        self._wheel_offsets = np.array([[a, a, -a, -a], [b, -b, b, -b], [0.0, 0.0, 0.0, 0.0]])
        self._grid = _grid_of(terrain)
        # Solids that reach above the belly: (centre x, centre y, half x, half y, index, name).
        self._boxes = [(0.5 * (b.x_min_m + b.x_max_m), 0.5 * (b.y_min_m + b.y_max_m), 0.5 * (b.x_max_m - b.x_min_m),
                        0.5 * (b.y_max_m - b.y_min_m), i, str(b.name))
                       for i, b in enumerate(getattr(terrain, "boxes", ())) if b.z_max_m > rover.wheel_clearance_m]
        # Rocks lower than the clearance pass under the belly: they never collide.
        self._rocks = [(i, r) for i, r in enumerate(getattr(terrain, "rocks", ()))
                       if r.height_m > rover.wheel_clearance_m]
        self._craters: tuple[Any, ...] = tuple(getattr(terrain, "craters", ()))
        self._crater_rim_m = [self._rim_height(c) for c in self._craters]
        yaw = _wrap(yaw_rad)
        roll = pitch = 0.0
        for _ in range(4):  # converge on the terrain from level
            z, roll, pitch, wheels = self._settle(x_m, y_m, yaw, roll, pitch)
        self._R_cache: FloatArray | None = None
        self._prev_angles: tuple[float, float, float] | None = None
        self._rate_dt_s = 1.0
        self._vel_arena = (0.0, 0.0, 0.0)
        self._accel_arena = (0.0, 0.0, 0.0)
        self._jitter: list[float] = []
        self.state = RoverState(t_s=t_s, x_m=x_m, y_m=y_m, z_m=z, roll_rad=roll, pitch_rad=pitch, yaw_rad=yaw,
                                v_m_s=0.0, omega_rad_s=0.0, left_m=0.0, right_m=0.0, left_m_s=0.0,
                                right_m_s=0.0)
        self._pen_now: dict[tuple[str, int, int], float] = {
            k: d for k, (d, _) in self._penetrations(x_m, y_m, yaw, wheels)}
        self._contacts: set[tuple[str, int, int]] = set(self._pen_now)

    # -- queries -----------------------------------------------------------------------------

    def R(self) -> FloatArray:
        """Body -> arena rotation now."""
        if self._R_cache is None:
            s = self.state
            self._R_cache = rotation_zyx(s.roll_rad, s.pitch_rad, s.yaw_rad)
        return self._R_cache.copy()

    def body_rates_rad_s(self) -> FloatArray:
        """Angular velocity in the body frame over the last step."""
        if self._prev_angles is None:
            return np.zeros(3)
        return rotation_log(rotation_zyx(*self._prev_angles).T @ self.R()) / self._rate_dt_s

    def lin_accel_arena_m_s2(self) -> FloatArray:
        """Linear acceleration of the body origin in the arena frame (low-passed)."""
        return np.array(self._accel_arena)

    def wheel_contacts_xy(self) -> FloatArray:
        """(4, 2) horizontal positions of the wheel contacts, order :data:`WHEELS`."""
        s = self.state
        offs = self.R() @ self._wheel_offsets
        return np.stack([s.x_m + offs[0], s.y_m + offs[1]], axis=1)

    # -- the step ----------------------------------------------------------------------------

    def step(self, dt_s: float, left_cmd_m_s: float, right_cmd_m_s: float,
             decel_m_s2: float | None = None, t_end_s: float | None = None) -> list[CollisionEvent]:
        """Advance by ``dt_s`` toward the wheel speed targets; returns collisions that began.

        ``t_end_s`` sets the time at the end of the step exactly (a caller counting steps keeps
        the clock free of accumulated rounding).
        """
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"physics step must be a positive finite time (got {dt_s})")
        if not (math.isfinite(left_cmd_m_s) and math.isfinite(right_cmd_m_s)):
            raise ValueError(f"wheel speed targets must be finite (got {left_cmd_m_s}, {right_cmd_m_s})")
        rv, s = self.rover, self.state
        vmax = rv.max_speed_m_s
        lim = (rv.max_accel_m_s2 if decel_m_s2 is None else decel_m_s2) * dt_s
        vl0, vr0 = s.left_m_s, s.right_m_s
        vl1 = vl0 + min(lim, max(-lim, min(vmax, max(-vmax, left_cmd_m_s)) - vl0))
        vr1 = vr0 + min(lim, max(-lim, min(vmax, max(-vmax, right_cmd_m_s)) - vr0))
        # Trapezoid over the step: exact for the piecewise-linear speed of an acceleration ramp.
        vl, vr = 0.5 * (vl0 + vl1), 0.5 * (vr0 + vr1)
        left_m, right_m = s.left_m + vl * dt_s, s.right_m + vr * dt_s
        sl, sr = self.slip_lr
        if self.slip_jitter > 0.0 and (sl > 0.0 or sr > 0.0):
            if not self._jitter:
                # Drawn in blocks: one generator call per 512 steps instead of one per step.
                self._jitter = (self._rng.standard_normal(1024) * self.slip_jitter).tolist()
            sl = min(0.95, max(0.0, sl * (1.0 + self._jitter.pop())))
            sr = min(0.95, max(0.0, sr * (1.0 + self._jitter.pop())))
        gl, gr = vl * (1.0 - sl), vr * (1.0 - sr)
        v = 0.5 * (gl + gr)
        omega = (gr - gl) / rv.track_m
        # Horizontal motion of a body moving along its own x axis on a slope (module doc, item 3).
        cp, cr = math.cos(s.pitch_rad), math.cos(s.roll_rad)
        v_h = v * cp
        yaw_rate = omega / max(1e-6, cp * cr)
        dpsi = yaw_rate * dt_s
        psi = s.yaw_rad
        if abs(dpsi) < 1e-9:
            x = s.x_m + v_h * dt_s * math.cos(psi + 0.5 * dpsi)
            y = s.y_m + v_h * dt_s * math.sin(psi + 0.5 * dpsi)
        else:
            # The exact arc of constant speed and turn rate.
            radius = v_h / yaw_rate
            x = s.x_m + radius * (math.sin(psi + dpsi) - math.sin(psi))
            y = s.y_m - radius * (math.cos(psi + dpsi) - math.cos(psi))
        yaw = _wrap(psi + dpsi)
        z, roll, pitch, wheels = self._settle(x, y, yaw, s.roll_rad, s.pitch_rad)

        t = s.t_s + dt_s if t_end_s is None else t_end_s
        events: list[CollisionEvent] = []
        old = self._pen_now
        new = self._penetrations(x, y, yaw, wheels)
        blocked = any(k[0] != "crater" and depth > old.get(k, 0.0) + 1e-9 for k, (depth, _) in new)
        contacts = {k for k, _ in new}
        if blocked:
            # Stopped against a wall or a rock: the pose stays, the wheels spin.
            x, y, yaw, z, roll, pitch = s.x_m, s.y_m, s.yaw_rad, s.z_m, s.roll_rad, s.pitch_rad
            v = omega = 0.0
        for key, (_, (cx, cy, detail)) in new:
            if key not in self._contacts:
                events.append(CollisionEvent(t, key[0], cx, cy, detail))  # type: ignore[arg-type]
        self._contacts = contacts if not blocked else contacts | set(old)
        if not blocked:
            self._pen_now = {k: d for k, (d, _) in new}

        # Rates and the rotation matrix are computed when asked for (the IMU needs them every
        # fourth step); the acceleration filter must see every step.
        self._prev_angles = (s.roll_rad, s.pitch_rad, s.yaw_rad)
        self._R_cache = None
        self._rate_dt_s = dt_s
        vx, vy, vz = (x - s.x_m) / dt_s, (y - s.y_m) / dt_s, (z - s.z_m) / dt_s
        ox, oy, oz = self._vel_arena
        alpha = dt_s / (self.accel_filter_s + dt_s)
        ax, ay, az = self._accel_arena
        self._accel_arena = (ax + alpha * ((vx - ox) / dt_s - ax), ay + alpha * ((vy - oy) / dt_s - ay),
                             az + alpha * ((vz - oz) / dt_s - az))
        self._vel_arena = (vx, vy, vz)
        self.state = RoverState(t, x, y, z, roll, pitch, yaw, v, omega, left_m, right_m, vl1, vr1)
        return events

    # -- terrain contact ---------------------------------------------------------------------

    def _settle(self, x: float, y: float, yaw: float, roll: float,
                pitch: float) -> tuple[float, float, float, list[tuple[float, float]]]:
        """z, roll, pitch on the four wheels from a guess of roll and pitch (one refinement).

        Also returns the wheel contact points (order :data:`WHEELS`) used for the heights.
        """
        a, b = self.rover.wheelbase_m / 2.0, self.rover.track_m / 2.0
        # The horizontal rows of R = Rz(yaw) Ry(pitch) Rx(roll), first two columns.
        cr, sr = math.cos(roll), math.sin(roll)
        cp, sp = math.cos(pitch), math.sin(pitch)
        cy, sy = math.cos(yaw), math.sin(yaw)
        r00, r01, r10, r11 = cy * cp, cy * sp * sr - sy * cr, sy * cp, sy * sp * sr + cy * cr
        wheels = [(x + r00 * u + r01 * w, y + r10 * u + r11 * w) for u, w in ((a, b), (a, -b), (-a, b), (-a, -b))]
        h0, h1, h2, h3 = self._heights(wheels)
        front, rear = 0.5 * (h0 + h1), 0.5 * (h2 + h3)
        left, right = 0.5 * (h0 + h2), 0.5 * (h1 + h3)
        pitch = math.asin(min(1.0, max(-1.0, -(front - rear) / self.rover.wheelbase_m)))
        roll = math.asin(min(1.0, max(-1.0, (left - right) / (self.rover.track_m * math.cos(pitch)))))
        return 0.25 * (h0 + h1 + h2 + h3), roll, pitch, wheels

    def _heights(self, points: list[tuple[float, float]]) -> list[float]:
        if self._grid is not None:
            h, cell, L, W = self._grid
            return [_bilinear_point(h, cell, L, W, px, py) for px, py in points]
        z = np.asarray(self.terrain.height_at(np.array([p[0] for p in points]), np.array([p[1] for p in points])),
                       dtype=np.float64)
        return [float(v) for v in z]

    def _rim_height(self, crater: Any) -> float:
        """The ground level around a crater: the mean height just outside its rim."""
        r = 0.6 * crater.diameter_m
        a = np.linspace(0.0, 2.0 * math.pi, 12, endpoint=False)
        h = self.terrain.height_at(crater.x_m + r * np.cos(a), crater.y_m + r * np.sin(a))
        return float(np.mean(h))

    def _penetrations(self, x: float, y: float, yaw: float, wheels: list[tuple[float, float]]
                      ) -> list[tuple[tuple[str, int, int], tuple[float, tuple[float, float, str]]]]:
        """Everything the body at (x, y, yaw) touches: key -> (depth_m, (x, y, detail))."""
        rv = self.rover
        hl, hw = rv.length_m / 2.0, rv.width_m / 2.0
        c, s = math.cos(yaw), math.sin(yaw)
        out: list[tuple[tuple[str, int, int], tuple[float, tuple[float, float, str]]]] = []
        reach = math.hypot(hl, hw)
        for bx, by, ex, ey, i, name in self._boxes:
            if abs(x - bx) > ex + reach or abs(y - by) > ey + reach:
                continue
            depth = _rect_box_overlap(x, y, c, s, hl, hw, bx, by, ex, ey)
            if depth > 0.0:
                corners = [(x + c * u - s * w, y + s * u + c * w) for u in (hl, -hl) for w in (hw, -hw)]
                inside = [p for p in corners if abs(p[0] - bx) <= ex and abs(p[1] - by) <= ey]
                px, py = inside[0] if inside else (x, y)
                out.append((("wall", i, 0), (depth, (px, py, name))))
        half_track = rv.track_m / 2.0
        for i, rock in self._rocks:
            dx, dy = rock.x_m - x, rock.y_m - y
            u, w = c * dx + s * dy, -s * dx + c * dy
            gap = math.hypot(max(abs(u) - hl, 0.0), max(abs(w) - half_track, 0.0))
            depth = rock.diameter_m / 2.0 - gap
            if depth > 0.0:
                out.append((("rock", i, 0), (depth, (rock.x_m, rock.y_m,
                                                      f"rock {i} {rock.height_m * 1000:.0f} mm high under the body"))))
        for i, cr in enumerate(self._craters):
            r2 = (cr.diameter_m / 2.0) ** 2
            near = [k for k, (wx, wy) in enumerate(wheels) if (wx - cr.x_m) ** 2 + (wy - cr.y_m) ** 2 < r2]
            if not near:
                continue
            heights = self._heights([wheels[k] for k in near])
            for k, hk in zip(near, heights, strict=True):
                depth = self._crater_rim_m[i] - hk
                if depth > rv.wheel_clearance_m:
                    wx, wy = wheels[k]
                    out.append((("crater", i, k), (depth - rv.wheel_clearance_m, (
                        wx, wy, f"crater {i}: {WHEELS[k]} wheel {depth * 1000:.0f} mm deep"))))
        return out


def _grid_of(terrain: Terrain) -> tuple[Any, float, float, float] | None:
    """The node grid of a :class:`marted.sim.world.World` for the fast scalar path, else None."""
    h = getattr(terrain, "heights_m", None)
    cell = getattr(terrain, "cell_m", None)
    arena = getattr(terrain, "arena", None)
    if not isinstance(h, np.ndarray) or h.ndim != 2 or cell is None or arena is None:
        return None
    grid: Any = memoryview(np.ascontiguousarray(h, dtype=np.float64))  # type: ignore[arg-type]
    return grid, float(cell), float(arena.length_m), float(arena.width_m)


def _bilinear_point(h: Any, cell: float, L: float, W: float, x: float, y: float) -> float:
    """One point of :meth:`World.height_at` (same bilinear, 0 outside the arena), without numpy."""
    if x != x or y != y:
        return math.nan
    if not (0.0 <= x <= L and 0.0 <= y <= W):
        return 0.0
    nx, ny = h.shape[1] - 1, h.shape[0] - 1
    u, v = x / cell, y / cell
    # u, v >= 0 here, so int() is floor; the far edge belongs to the last cell.
    i, j = int(u), int(v)
    if i > nx - 1:
        i = nx - 1
    if j > ny - 1:
        j = ny - 1
    fu, fv = u - i, v - j
    h00, h01, h10, h11 = h[j, i], h[j, i + 1], h[j + 1, i], h[j + 1, i + 1]
    return float(h00 + fu * (h01 - h00) + fv * (h10 - h00) + fu * fv * (h00 - h01 - h10 + h11))


def _rect_box_overlap(x: float, y: float, c: float, s: float, hl: float, hw: float, bx: float, by: float,
                      ex: float, ey: float) -> float:
    """Penetration depth of a rotated rectangle into an axis-aligned box (separating axes)."""
    best = math.inf
    for ax, ay in ((1.0, 0.0), (0.0, 1.0), (c, s), (-s, c)):
        r_rect = hl * abs(c * ax + s * ay) + hw * abs(-s * ax + c * ay)
        r_box = ex * abs(ax) + ey * abs(ay)
        overlap = r_rect + r_box - abs((x - bx) * ax + (y - by) * ay)
        if overlap <= 0.0:
            return 0.0
        best = min(best, overlap)
    return best
