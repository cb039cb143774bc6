"""Top-down pictures of a simulated world (Pillow only): heightmap, obstacles, zones, walls, bin.

The floor is colour-mapped by height (blue below the mean floor, sand around it, red-brown
above) and hillshaded so rocks and craters stand out; rocks (``R1``...) and craters (``C1``...)
are outlined and labelled with their size; walls, the bin and unmapped boxes are drawn as
solids. An optional point cloud (a simulated LIDAR sweep) is drawn on top, coloured by height.
The output depends only on its inputs, so the same world gives the same bytes.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import numpy.typing as npt
from PIL import Image, ImageDraw, ImageFont

from marted.sim.world import World

FloatArray = npt.NDArray[np.float64]

_MARGIN_M = 0.8
_HEADER_PX = 44
# Colour anchors for the height normalised to [-1, 1].
_ANCHORS = np.array([-1.0, -0.35, 0.0, 0.35, 1.0])
_COLOURS = np.array([[30, 60, 150], [110, 150, 200], [214, 190, 150], [196, 120, 70], [120, 40, 30]], dtype=float)


def _colour_map(t: FloatArray) -> FloatArray:
    return np.asarray(np.stack([np.interp(t, _ANCHORS, _COLOURS[:, k]) for k in range(3)], axis=-1),
                      dtype=np.float64)


def _hillshade(z: FloatArray, px_m: float, azimuth_deg: float = 315.0, altitude_deg: float = 45.0) -> FloatArray:
    """Lambert shading of the surface under a light from the north-west (image up-left)."""
    dz_dy, dz_dx = np.gradient(z, px_m)
    # Exaggerate relief so centimetre undulations show.
    dz_dx, dz_dy = 3.0 * dz_dx, 3.0 * dz_dy
    az, alt = math.radians(azimuth_deg), math.radians(altitude_deg)
    light = np.array([-math.sin(az), math.cos(az)]) * math.cos(alt)
    norm = np.sqrt(1.0 + dz_dx**2 + dz_dy**2)
    shade = (-dz_dx * light[0] - dz_dy * light[1] + math.sin(alt)) / norm
    return np.asarray(np.clip(shade / math.sin(alt), 0.0, 1.5), dtype=np.float64)


def pixel_mapping(world: World, px_per_m: float = 100.0) -> Callable[[float, float], tuple[float, float]]:
    """Arena metres -> pixel coordinates of the image :func:`render_world` draws (for overlays)."""
    a = world.arena
    x0, y0 = -_MARGIN_M, -_MARGIN_M
    h_px = round((a.width_m + 2 * _MARGIN_M) * px_per_m)

    def to_px(x_m: float, y_m: float) -> tuple[float, float]:
        return (x_m - x0) * px_per_m, _HEADER_PX + h_px - (y_m - y0) * px_per_m

    return to_px


def render_world(world: World, px_per_m: float = 100.0, points_m: FloatArray | None = None,
                 sensor_xy_m: tuple[float, float] | None = None) -> Image.Image:
    """The world seen from above, arena x to the right and y up."""
    a = world.arena
    x0, y0 = -_MARGIN_M, -_MARGIN_M
    w_px = round((a.length_m + 2 * _MARGIN_M) * px_per_m)
    h_px = round((a.width_m + 2 * _MARGIN_M) * px_per_m)
    to_px = pixel_mapping(world, px_per_m)

    xs = x0 + (np.arange(w_px) + 0.5) / px_per_m
    ys = y0 + (h_px - np.arange(h_px) - 0.5) / px_per_m
    X, Y = np.meshgrid(xs, ys)
    Z = np.asarray(world.height_at(X, Y))
    inside = (X >= 0) & (a.length_m >= X) & (Y >= 0) & (a.width_m >= Y)
    span = max(abs(world.terrain_min_m), abs(world.terrain_max_m), 1e-3)
    rgb = _colour_map(np.clip(Z / span, -1.0, 1.0)) * (0.45 + 0.55 * _hillshade(Z, 1.0 / px_per_m))[..., None]
    rgb = np.where(inside[..., None], rgb, 235.0)
    canvas = np.full((h_px + _HEADER_PX, w_px, 3), 255, dtype=np.uint8)
    canvas[_HEADER_PX:] = np.clip(rgb, 0, 255).astype(np.uint8)
    img = Image.fromarray(canvas, "RGB")
    draw = ImageDraw.Draw(img)
    font = ImageFont.load_default()

    # Zones: dashed boundaries and names.
    for zone in (a.start_zone, a.obstacle_zone, a.mining_zone):
        px0, py_top = to_px(zone.x_min_m, a.width_m)
        draw.text((px0 + 4, py_top + 4), f"{zone.name} zone", fill=(20, 20, 20), font=font)
        if zone.x_min_m > 0:
            _, py_bot = to_px(zone.x_min_m, 0.0)
            for k in range(int(py_top), int(py_bot), 12):
                draw.line([(px0, k), (px0, min(k + 6, py_bot))], fill=(255, 255, 255), width=2)

    # Solids: walls, bin, unmapped boxes.
    for b in world.boxes:
        fill = (60, 60, 60) if b.name.startswith("wall") else (
            (150, 110, 40) if b.name == "bin" else (200, 0, 200))
        p0, p1 = to_px(b.x_min_m, b.y_max_m), to_px(b.x_max_m, b.y_min_m)
        draw.rectangle([p0, (max(p1[0], p0[0] + 1), max(p1[1], p0[1] + 1))], fill=fill)
        if b.name == "bin":
            draw.text((p0[0] - 28, (p0[1] + p1[1]) / 2 - 6), "bin", fill=(90, 60, 10), font=font)
        elif b.name.startswith("unmapped"):
            draw.text((p1[0] + 3, p0[1]), "pillar", fill=(150, 0, 150), font=font)

    # Obstacles, outlined at their footprint and labelled.
    for k, r in enumerate(world.rocks, 1):
        cx, cy = to_px(r.x_m, r.y_m)
        rad = r.diameter_m / 2 * px_per_m
        draw.ellipse([cx - rad, cy - rad, cx + rad, cy + rad], outline=(220, 0, 0), width=2)
        draw.text((cx + rad + 3, cy - 12), f"R{k} {r.diameter_m * 1000:.0f}/{r.height_m * 1000:.0f}mm",
                  fill=(160, 0, 0), font=font)
    for k, c in enumerate(world.craters, 1):
        cx, cy = to_px(c.x_m, c.y_m)
        rad = c.diameter_m / 2 * px_per_m
        draw.ellipse([cx - rad, cy - rad, cx + rad, cy + rad], outline=(0, 40, 220), width=2)
        draw.text((cx + rad + 3, cy - 12), f"C{k} {c.diameter_m * 1000:.0f}/-{c.depth_m * 1000:.0f}mm",
                  fill=(0, 30, 160), font=font)

    if points_m is not None and len(points_m):
        pts = np.asarray(points_m, dtype=np.float64)
        t = np.clip((pts[:, 2] + 0.1) / 0.6, 0.0, 1.0)
        for (px, py), tk in zip((to_px(x, y) for x, y in pts[:, :2]), t, strict=True):
            draw.point((px, py), fill=(int(255 * tk), 40, int(255 * (1 - tk))))
    if sensor_xy_m is not None:
        sx, sy = to_px(*sensor_xy_m)
        draw.ellipse([sx - 4, sy - 4, sx + 4, sy + 4], outline=(0, 0, 0), fill=(255, 255, 0))

    # Frame: origin and axes, scale bar, title.
    ox, oy = to_px(0.0, 0.0)
    draw.line([(ox, oy), (ox + 40, oy)], fill=(0, 0, 0), width=2)
    draw.line([(ox, oy), (ox, oy - 40)], fill=(0, 0, 0), width=2)
    draw.text((ox + 42, oy - 6), "x", fill=(0, 0, 0), font=font)
    draw.text((ox - 4, oy - 54), "y", fill=(0, 0, 0), font=font)
    sx0, sy0 = to_px(a.length_m - 1.0, -0.5)
    draw.line([(sx0, sy0), (sx0 + px_per_m, sy0)], fill=(0, 0, 0), width=3)
    draw.text((sx0 + px_per_m / 2 - 8, sy0 + 4), "1 m", fill=(0, 0, 0), font=font)
    draw.text((8, 6), f"marted world  seed {world.seed}  arena {a.length_m} x {a.width_m} m  "
              f"floor {world.terrain_min_m * 1000:+.0f} .. {world.terrain_max_m * 1000:+.0f} mm  "
              "(rocks: diameter/height, craters: diameter/depth)", fill=(0, 0, 0), font=font)
    # Colour bar for the height scale.
    bar_x, bar_w = 8, 240
    for k in range(bar_w):
        col = _colour_map(np.array([-1.0 + 2.0 * k / (bar_w - 1)]))[0]
        draw.line([(bar_x + k, 24), (bar_x + k, 36)], fill=tuple(int(v) for v in col))
    draw.text((bar_x + bar_w + 6, 24), f"-{span * 1000:.0f} .. +{span * 1000:.0f} mm", fill=(0, 0, 0), font=font)
    return img


def save_png(img: Image.Image, path: str) -> None:
    """PNG without metadata that could vary between runs."""
    img.save(path, format="PNG", optimize=False)
