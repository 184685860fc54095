"""Curriculum terrain map: one row per terrain type, one column per difficulty level.

Tile ``(terrain_id, level)`` is a ``tile_size`` square with its lower corner at world
``(level * tile_size, terrain_id * tile_size)``; a flat border at height 0 surrounds the map.
Every tile is first described by its surface height at the cells of a ``horizontal_scale``
grid; the collision geometry is derived from that description so the two agree:

* box terrains (flat, stairs, gaps, climbs): constant-height regions merged into axis-aligned
  boxes whose tops are the surface and whose bottoms share one depth below the deepest floor;
  all box edges lie on cell boundaries, so the height grid is exact there;
* rough: one MuJoCo height field per tile (smooth value noise, flat start platform);
* slopes: flat boxes plus one rotated box whose top face is the ramp plane.

Heights are in m, horizontal positions in m in the world frame unless stated otherwise.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from itertools import pairwise

import numpy as np

from common.config import NUM_LEVELS, POINT_TRACKING_TASKS, TERRAINS, TerrainConfig
from sim.height_grid import HeightGrid

BORDER = 3.0  # flat margin around the map, m
GOAL_MARGIN = 0.5  # goal this far before the tile end, m
FIRST_OBSTACLE = 1.0  # first obstacle this far after the start platform, m
OBSTACLE_END_MARGIN = 0.5  # no obstacle within this distance of the tile end, m
ROUGH_BLEND = 0.5  # rough noise fades in over this distance from the platform, m
ROUGH_OCTAVE2 = 0.35  # amplitude of the second (double-frequency) noise octave
SLAB_MARGIN = 0.02  # extra ramp-box thickness below the fill depth, m
FLOOR_MARGIN = 0.5  # box bottoms this far below the lowest surface, m

VELOCITY_TASKS: tuple[str, ...] = ("flat", "ascend", "descend")
_RGBA: dict[str, str] = {
    "flat": "0.55 0.58 0.62 1",
    "ascend": "0.62 0.55 0.45 1",
    "descend": "0.52 0.47 0.40 1",
    "gap": "0.45 0.55 0.62 1",
    "climb_up": "0.60 0.50 0.55 1",
    "climb_down": "0.52 0.43 0.48 1",
    "rough": "0.45 0.58 0.45 1",
    "slope_up": "0.62 0.60 0.45 1",
    "slope_down": "0.55 0.52 0.38 1",
    "border": "0.40 0.42 0.45 1",
}


# --------------------------------------------------------------------------- parameters


def level_value(bounds: tuple[float, float], level: int) -> float:
    """Linear curriculum value ``lo + (hi - lo) * level / (NUM_LEVELS - 1)``."""
    lo, hi = bounds
    return lo + (hi - lo) * level / (NUM_LEVELS - 1)


def to_cells(length: float, cell: float) -> int:
    """Length (m) rounded to a whole number of cells (halves round up)."""
    return math.floor(length / cell + 0.5 + 1e-9)


def level_parameter(cfg: TerrainConfig, terrain: str, level: int) -> float:
    """The level's realised parameter: step/obstacle height or gap width (m), slope (deg),
    rough peak-to-peak height (m); 0.0 for flat. Gap widths are rounded to the grid cell."""
    if terrain in ("ascend", "descend"):
        return level_value(cfg.step_height, level)
    if terrain == "gap":
        cell = cfg.horizontal_scale
        return to_cells(level_value(cfg.gap_width, level), cell) * cell
    if terrain in ("climb_up", "climb_down"):
        return level_value(cfg.obstacle_height, level)
    if terrain == "rough":
        return level_value(cfg.rough_height, level)
    if terrain in ("slope_up", "slope_down"):
        return level_value(cfg.slope_deg, level)
    return 0.0


def obstacle_positions(cfg: TerrainConfig) -> np.ndarray:
    """Tile-local x of the course obstacles (gap centres / risers), m, rounded to cells [K]."""
    cell = cfg.horizontal_scale
    xs = []
    x = cfg.platform_size + FIRST_OBSTACLE
    while x < cfg.tile_size - OBSTACLE_END_MARGIN:
        xs.append(to_cells(x, cell) * cell)
        x += cfg.obstacle_spacing
    return np.asarray(xs, dtype=np.float64)


def course_waypoints_x(cfg: TerrainConfig, terrain: str) -> np.ndarray:
    """Tile-local x of the waypoints, m [K]: landings midway between consecutive obstacles
    for point-tracking tasks, then the goal at ``tile_size - GOAL_MARGIN``."""
    goal = cfg.tile_size - GOAL_MARGIN
    if terrain not in POINT_TRACKING_TASKS:
        return np.array([goal])
    obs = obstacle_positions(cfg)
    mids = 0.5 * (obs[:-1] + obs[1:])
    return np.append(mids[mids < goal], goal)


# --------------------------------------------------------------------------- tile surfaces


@dataclass
class TileSpec:
    """Tile-local description; cell ``(i, j)`` centre is at ``((i + .5) h, (j + .5) h)``.

    surface: [n, n] collision height at cell centres, m.
    box_tops: [n, n] tops of the axis-aligned boxes (merged into rectangles), or None.
    ramp: ``(x0, x1, z0, z1)``: plane from (x0, z0) to (x1, z1) over the tile width, or None.
    hfield: [nv, nv] height-field vertex heights indexed (x, y), m, or None.
    """

    surface: np.ndarray
    box_tops: np.ndarray | None = None
    ramp: tuple[float, float, float, float] | None = None
    hfield: np.ndarray | None = None


def _boxes_only(surface: np.ndarray) -> TileSpec:
    return TileSpec(surface=surface, box_tops=surface)


def _platform_span(n: int, platform_cells: int) -> tuple[int, int]:
    """Cell range [a, b) of a platform centred in a tile of n cells."""
    a = (n - platform_cells) // 2
    return a, a + platform_cells


def stairs_surface(
    n: int, platform_cells: int, tread_cells: int, step: float, up: bool
) -> np.ndarray:
    """Pyramid stairs [n, n]: square rings of ``tread_cells`` around a centred platform.

    up: platform at 0, ring k at k*step. Otherwise ring k at (rings - k)*step (outer ring 0).
    """
    a, b = _platform_span(n, platform_cells)
    idx = np.arange(n)
    d1 = np.maximum(np.maximum(a - idx, idx - (b - 1)), 0)  # cells outside the platform
    dist = np.maximum(d1[:, None], d1[None, :])
    ring = (dist + tread_cells - 1) // max(tread_cells, 1)
    level = ring if up else ring.max() - ring
    return level.astype(np.float64) * step


def _obstacle_cells(cfg: TerrainConfig) -> np.ndarray:
    return np.rint(obstacle_positions(cfg) / cfg.horizontal_scale).astype(np.int64)


def gap_surface(cfg: TerrainConfig, n: int, width: float) -> np.ndarray:
    """Course of full-width pits [n, n]: surface 0, pit floors at ``-floor_depth``."""
    cell = cfg.horizontal_scale
    w = to_cells(width, cell)
    surf = np.zeros((n, n))
    for c in _obstacle_cells(cfg):
        start = math.floor(c - w / 2 + 0.5)
        surf[max(start, 0) : min(start + w, n), :] = -cfg.floor_depth
    return surf


def climb_surface(cfg: TerrainConfig, n: int, height: float, up: bool) -> np.ndarray:
    """Staircase of big steps along x [n, n]: each obstacle raises (up) or lowers the surface
    by ``height``; climb_down starts at ``K * height`` and ends at 0."""
    cells = _obstacle_cells(cfg)
    section = np.searchsorted(cells, np.arange(n), side="right")
    level = section if up else len(cells) - section
    return np.repeat((level * height)[:, None], n, axis=1).astype(np.float64)


def value_noise(
    xs: np.ndarray, ys: np.ndarray, spacing: float, rng: np.random.Generator
) -> np.ndarray:
    """Cosine-interpolated random lattice in [-1, 1] at points xs [nx] x ys [ny] -> [nx, ny]."""
    off = rng.uniform(0.0, spacing, size=2)
    gx, gy = (xs + off[0]) / spacing, (ys + off[1]) / spacing
    lattice = rng.uniform(-1.0, 1.0, size=(int(gx.max()) + 2, int(gy.max()) + 2))
    ix, iy = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
    wx = (0.5 - 0.5 * np.cos(np.pi * (gx - ix)))[:, None]
    wy = (0.5 - 0.5 * np.cos(np.pi * (gy - iy)))[None, :]
    i0, i1, j0, j1 = ix[:, None], ix[:, None] + 1, iy[None, :], iy[None, :] + 1
    lo = lattice[i0, j0] * (1 - wy) + lattice[i0, j1] * wy
    hi = lattice[i1, j0] * (1 - wy) + lattice[i1, j1] * wy
    return lo * (1 - wx) + hi * wx


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def rough_vertices(
    cfg: TerrainConfig, height: float, frequency: float, rng: np.random.Generator
) -> np.ndarray:
    """Height-field vertex heights [nv, nv] (x, y), m: two octaves of value noise with lattice
    spacing ``100 / frequency`` m, peak-to-peak exactly ``height``, 0 on the start platform
    (x in [0, platform], centred in y), blended in over ``ROUGH_BLEND``."""
    nv = max(to_cells(cfg.tile_size, cfg.rough_cell), 1) + 1
    v = np.linspace(0.0, cfg.tile_size, nv)
    spacing = 100.0 / frequency
    noise = value_noise(v, v, spacing, rng) + ROUGH_OCTAVE2 * value_noise(v, v, spacing / 2, rng)
    p = cfg.platform_size
    y0, y1 = 0.5 * (cfg.tile_size - p), 0.5 * (cfg.tile_size + p)
    dx = np.maximum(v - p, 0.0)[:, None]
    dy = np.maximum(np.maximum(y0 - v, v - y1), 0.0)[None, :]
    z = noise * _smoothstep(np.hypot(dx, dy) / ROUGH_BLEND)
    ptp = float(z.max() - z.min())
    return z * (height / ptp) if ptp > 0 else np.zeros_like(z)


def hfield_surface(
    vertices: np.ndarray, size: float, pts_x: np.ndarray, pts_y: np.ndarray
) -> np.ndarray:
    """MuJoCo height-field surface at points pts_x [nx] x pts_y [ny] -> [nx, ny], m.

    ``vertices`` [nv, nv] (x, y) span a square of side ``size`` from the origin; each lattice
    cell is split along its (i, j)-(i+1, j+1) diagonal, as MuJoCo triangulates it.
    """
    nv = vertices.shape[0]
    step = size / (nv - 1)
    gx = np.clip(pts_x / step, 0, nv - 1 - 1e-9)[:, None]
    gy = np.clip(pts_y / step, 0, nv - 1 - 1e-9)[None, :]
    i, j = np.floor(gx).astype(np.int64), np.floor(gy).astype(np.int64)
    u, w = gx - i, gy - j
    h00, h11 = vertices[i, j], vertices[i + 1, j + 1]
    h10, h01 = vertices[i + 1, j], vertices[i, j + 1]
    lower = (1 - u) * h00 + (u - w) * h10 + w * h11  # u >= w
    upper = (1 - w) * h00 + (w - u) * h01 + u * h11
    return np.where(u >= w, lower, upper)


def _normalised(vertices: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Vertex heights rounded as written to MJCF: (normalised [0, 1], min, range)."""
    lo, hi = float(vertices.min()), float(vertices.max())
    norm = np.round((vertices - lo) / (hi - lo), 6)
    return norm, lo, hi - lo


def rough_tile(
    cfg: TerrainConfig, n: int, height: float, frequency: float, rng: np.random.Generator
) -> TileSpec:
    """Rough tile: height-field vertices and the surface they define at the cell centres."""
    verts = rough_vertices(cfg, height, frequency, rng)
    if float(verts.max() - verts.min()) <= 1e-6:
        return _boxes_only(np.zeros((n, n)))
    norm, lo, span = _normalised(verts)
    verts = lo + norm * span
    c = (np.arange(n) + 0.5) * cfg.horizontal_scale
    return TileSpec(surface=hfield_surface(verts, cfg.tile_size, c, c), hfield=verts)


def slope_tile(cfg: TerrainConfig, n: int, angle_deg: float, up: bool) -> TileSpec:
    """Platform then a plane ramp along +x at ``angle_deg``.

    up: platform at 0, ramp rising to the top. Down: platform raised, ramp falling to 0.
    The ramp box must fill down to height 0 without poking out of the tile, which bounds its
    run: slope_up keeps a short top landing where a steep ramp would otherwise overhang the
    next tile (at 30 deg the ramp spans about 4.8 of the 6 m after the platform).
    """
    cell = cfg.horizontal_scale
    if angle_deg <= 0:
        return _boxes_only(np.zeros((n, n)))
    th = math.radians(angle_deg)
    s, tan = math.sin(th), math.tan(th)
    x0 = to_cells(cfg.platform_size, cell) * cell
    room = n * cell - x0
    if up:
        run = (room - SLAB_MARGIN * s) / (1 + s * s)
    else:
        run = min(room, (x0 - SLAB_MARGIN * s) / (s * s))
    run_cells = max(math.floor(run / cell + 1e-9), 1)
    x1 = x0 + run_cells * cell
    rise = run_cells * cell * tan
    xc = (np.arange(n) + 0.5) * cell
    ramp = np.clip(xc - x0, 0.0, x1 - x0) * tan
    profile = ramp if up else rise - ramp
    tops = np.where(xc < x1, 0.0, rise) if up else np.where(xc < x0, rise, 0.0)
    z0, z1 = (0.0, rise) if up else (rise, 0.0)
    return TileSpec(
        surface=np.repeat(profile[:, None], n, axis=1),
        box_tops=np.repeat(tops[:, None], n, axis=1),
        ramp=(x0, x1, z0, z1),
    )


def tile_spec(cfg: TerrainConfig, terrain: str, level: int, seed: int) -> TileSpec:
    """Tile-local surface and collision description of one (terrain, level) tile."""
    cell = cfg.horizontal_scale
    n = to_cells(cfg.tile_size, cell)
    platform = to_cells(cfg.platform_size, cell)
    value = level_parameter(cfg, terrain, level)
    if terrain in ("ascend", "descend"):
        tread = max(to_cells(cfg.step_width, cell), 1)
        return _boxes_only(stairs_surface(n, platform, tread, value, terrain == "ascend"))
    if terrain == "gap":
        return _boxes_only(gap_surface(cfg, n, value))
    if terrain in ("climb_up", "climb_down"):
        return _boxes_only(climb_surface(cfg, n, value, terrain == "climb_up"))
    if terrain == "rough":
        rng = np.random.default_rng([seed, TERRAINS.index(terrain), level])
        freq = level_value(cfg.rough_frequency, level)
        return rough_tile(cfg, n, value, freq, rng)
    if terrain in ("slope_up", "slope_down"):
        return slope_tile(cfg, n, value, terrain == "slope_up")
    return _boxes_only(np.zeros((n, n)))


# --------------------------------------------------------------------------- geometry


def merge_rectangles(tops: np.ndarray) -> list[tuple[int, int, int, int, float]]:
    """Cover a [nx, ny] height array with constant-height rectangles.

    Returns ``(i0, i1, j0, j1, height)`` cell ranges ``[i0, i1) x [j0, j1)``: runs of equal
    height along y are extended along x while they repeat unchanged.
    """
    nx = tops.shape[0]
    opened: dict[tuple[int, int, float], int] = {}
    out: list[tuple[int, int, int, int, float]] = []
    for i in range(nx + 1):
        if 0 < i < nx and np.array_equal(tops[i], tops[i - 1]):
            continue
        runs: set[tuple[int, int, float]] = set()
        if i < nx:
            row = tops[i]
            cuts = np.concatenate(([0], np.flatnonzero(row[1:] != row[:-1]) + 1, [len(row)]))
            runs = {(int(a), int(b), float(row[a])) for a, b in pairwise(cuts)}
        for key in [k for k in opened if k not in runs]:
            out.append((opened.pop(key), i, key[0], key[1], key[2]))
        for key in runs:
            opened.setdefault(key, i)
    return sorted(out)


def _f(v: float) -> str:
    return format(float(v), ".9g")


def _vec(values: Iterable[float]) -> str:
    return " ".join(_f(v) for v in values)


def box_xml(
    x0: float, x1: float, y0: float, y1: float, top: float, bottom: float, rgba: str
) -> str:
    """Axis-aligned box geom spanning [x0, x1] x [y0, y1] x [bottom, top]."""
    pos = (0.5 * (x0 + x1), 0.5 * (y0 + y1), 0.5 * (top + bottom))
    size = (0.5 * (x1 - x0), 0.5 * (y1 - y0), 0.5 * (top - bottom))
    return f'<geom type="box" pos="{_vec(pos)}" size="{_vec(size)}" rgba="{rgba}"/>'


def ramp_xml(
    ramp: tuple[float, float, float, float], ox: float, oy: float, width: float, rgba: str
) -> str:
    """Rotated box whose top face is the ramp plane; thick enough to fill down to height
    ``min(z0, z1)`` under the whole ramp."""
    x0, x1, z0, z1 = ramp
    run, rise = x1 - x0, z1 - z0
    alpha = math.atan2(rise, run)
    thick = run * abs(math.sin(alpha)) + SLAB_MARGIN
    normal = (-math.sin(alpha), math.cos(alpha))
    cx = ox + 0.5 * (x0 + x1) - 0.5 * thick * normal[0]
    cz = 0.5 * (z0 + z1) - 0.5 * thick * normal[1]
    size = (0.5 * math.hypot(run, rise), 0.5 * width, 0.5 * thick)
    quat = (math.cos(-alpha / 2), 0.0, math.sin(-alpha / 2), 0.0)
    return (
        f'<geom type="box" pos="{_vec((cx, oy + 0.5 * width, cz))}" size="{_vec(size)}" '
        f'quat="{_vec(quat)}" rgba="{rgba}"/>'
    )


def hfield_xml(
    name: str, vertices: np.ndarray, ox: float, oy: float, side: float, bottom: float
) -> tuple[str, str]:
    """(asset, geom) MJCF for a square height field with lower corner (ox, oy).

    MuJoCo rescales ``elevation`` to [0, 1] by its min and max, lists rows from +y down to -y,
    and places the surface at ``pos_z + elevation * size[2]`` above a base ``size[3]`` deep.
    """
    norm, lo, span = _normalised(vertices)
    nv = vertices.shape[0]
    rows = norm.T[::-1]  # MJCF rows: y descending, each over x ascending
    elevation = " ".join(format(v, ".6f") for v in rows.ravel())
    half = 0.5 * side
    asset = (
        f'<hfield name="{name}" nrow="{nv}" ncol="{nv}" '
        f'size="{_vec((half, half, span, lo - bottom))}" elevation="{elevation}"/>'
    )
    geom = (
        f'<geom name="{name}" type="hfield" hfield="{name}" '
        f'pos="{_vec((ox + half, oy + half, lo))}" rgba="{_RGBA["rough"]}"/>'
    )
    return asset, geom


def tile_geoms(
    spec: TileSpec,
    terrain: str,
    level: int,
    origin: tuple[float, float],
    cell: float,
    bottom: float,
) -> tuple[list[str], list[str]]:
    """(geoms, assets) MJCF strings of one tile at world ``origin``; box bottoms at ``bottom``."""
    ox, oy = origin
    rgba = _RGBA[terrain]
    geoms: list[str] = []
    assets: list[str] = []
    if spec.box_tops is not None:
        for i0, i1, j0, j1, top in merge_rectangles(spec.box_tops):
            xs = (ox + i0 * cell, ox + i1 * cell)
            ys = (oy + j0 * cell, oy + j1 * cell)
            geoms.append(box_xml(*xs, *ys, top, bottom, rgba))
    side = spec.surface.shape[0] * cell
    if spec.ramp is not None:
        geoms.append(ramp_xml(spec.ramp, ox, oy, side, rgba))
    if spec.hfield is not None:
        asset, geom = hfield_xml(f"{terrain}_{level}", spec.hfield, ox, oy, side, bottom)
        assets.append(asset)
        geoms.append(geom)
    return geoms, assets


def border_geoms(width: float, depth: float, margin: float, bottom: float) -> list[str]:
    """Four flat boxes (top 0) framing the map [0, width] x [0, depth] by ``margin``."""
    m, rgba = margin, _RGBA["border"]
    return [
        box_xml(-m, width + m, -m, 0.0, 0.0, bottom, rgba),
        box_xml(-m, width + m, depth, depth + m, 0.0, bottom, rgba),
        box_xml(-m, 0.0, 0.0, depth, 0.0, bottom, rgba),
        box_xml(width, width + m, 0.0, depth, 0.0, bottom, rgba),
    ]


# --------------------------------------------------------------------------- map


@dataclass
class TerrainMap:
    """The assembled terrain: height grid, MJCF geoms/assets and per-tile task geometry."""

    grid: HeightGrid
    geoms_xml: str
    assets_xml: str
    tile_size: float
    num_levels: int
    params: np.ndarray = field(repr=False)  # [num_terrains, num_levels] realised parameters
    spawns: np.ndarray = field(repr=False)  # [num_terrains, num_levels, 3] platform centres
    goals: tuple[tuple[np.ndarray, ...], ...] = field(repr=False)  # [terrain][level] -> [K, 3]
    # [num_terrains, num_levels] lowest walkable surface, m; None: from each tile (the map)
    fall_reference: np.ndarray | None = field(default=None, repr=False)

    def _check(self, terrain_id: int, level: int) -> tuple[int, int]:
        if isinstance(terrain_id, bool) or not isinstance(terrain_id, (int, np.integer)):
            raise ValueError(f"terrain_id must be an integer, got {terrain_id!r}")
        if not 0 <= terrain_id < len(TERRAINS):
            raise ValueError(f"unknown terrain_id {terrain_id}: expected 0..{len(TERRAINS) - 1}")
        if isinstance(level, bool) or not isinstance(level, (int, np.integer)):
            raise ValueError(f"level must be an integer, got {level!r}")
        if not 0 <= level < self.num_levels:
            raise ValueError(f"level {level} out of range: expected 0..{self.num_levels - 1}")
        return int(terrain_id), int(level)

    def tile_origin(self, terrain_id: int, level: int) -> tuple[float, float]:
        """World (x, y) of the tile's lower corner, m."""
        t, lv = self._check(terrain_id, level)
        return lv * self.tile_size, t * self.tile_size

    def spawn_point(self, terrain_id: int, level: int) -> np.ndarray:
        """Start-platform centre and its surface height, world m [3]."""
        t, lv = self._check(terrain_id, level)
        return self.spawns[t, lv].copy()

    def waypoints(self, terrain_id: int, level: int) -> np.ndarray:
        """Course waypoints on the centreline, world m [K, 3], increasing x; the last is the
        goal at ``tile_size - 0.5`` tile-local (the only one outside point-tracking tasks)."""
        t, lv = self._check(terrain_id, level)
        return self.goals[t][lv].copy()

    def parameter(self, terrain_id: int, level: int) -> float:
        """Realised difficulty parameter (m, or deg for slopes; 0.0 for flat)."""
        t, lv = self._check(terrain_id, level)
        return float(self.params[t, lv])


def _validate(cfg: TerrainConfig, seed: int) -> None:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    cells = cfg.tile_size / cfg.horizontal_scale
    if abs(cells - round(cells)) > 1e-6:
        raise ValueError(
            f"tile_size {cfg.tile_size} must be a multiple of horizontal_scale "
            f"{cfg.horizontal_scale}"
        )


def _spawn_local(cfg: TerrainConfig, terrain: str) -> tuple[float, float]:
    """Tile-local platform centre, m (centred for velocity tasks, at the course start else)."""
    cell = cfg.horizontal_scale
    n, p = to_cells(cfg.tile_size, cell), to_cells(cfg.platform_size, cell)
    a, b = _platform_span(n, p)
    yc = 0.5 * (a + b) * cell
    return (yc, yc) if terrain in VELOCITY_TASKS else (0.5 * p * cell, yc)


def build_terrain_map(cfg: TerrainConfig, seed: int = 0) -> TerrainMap:
    """Assemble the full curriculum map (deterministic for a given ``seed``)."""
    _validate(cfg, seed)
    cell = cfg.horizontal_scale
    n = to_cells(cfg.tile_size, cell)
    b = to_cells(BORDER, cell)
    tile = n * cell
    rows, cols = len(TERRAINS), NUM_LEVELS
    heights = np.zeros((cols * n + 2 * b, rows * n + 2 * b), dtype=np.float32)
    specs: dict[tuple[int, int], TileSpec] = {}
    for t, name in enumerate(TERRAINS):
        for lv in range(cols):
            spec = tile_spec(cfg, name, lv, int(seed))
            specs[t, lv] = spec
            i0, j0 = b + lv * n, b + t * n
            heights[i0 : i0 + n, j0 : j0 + n] = spec.surface
    grid = HeightGrid(heights, origin=(-b * cell, -b * cell), cell=cell)
    bottom = float(heights.min()) - FLOOR_MARGIN

    geoms = border_geoms(cols * tile, rows * tile, b * cell, bottom)
    assets: list[str] = []
    params = np.zeros((rows, cols))
    spawns = np.zeros((rows, cols, 3))
    goals: list[tuple[np.ndarray, ...]] = []
    for t, name in enumerate(TERRAINS):
        wx_local = course_waypoints_x(cfg, name)
        sx, sy = _spawn_local(cfg, name)
        row_goals = []
        for lv in range(cols):
            origin = (lv * tile, t * tile)
            g, a = tile_geoms(specs[t, lv], name, lv, origin, cell, bottom)
            geoms += g
            assets += a
            params[t, lv] = level_parameter(cfg, name, lv)
            x, y = origin[0] + sx, origin[1] + sy
            spawns[t, lv] = (x, y, grid.sample(np.array([x]), np.array([y]))[0])
            wx = origin[0] + wx_local
            wy = np.full_like(wx, y)
            row_goals.append(np.stack([wx, wy, grid.sample(wx, wy).astype(np.float64)], axis=1))
        goals.append(tuple(row_goals))
    return TerrainMap(
        grid=grid,
        geoms_xml="\n    ".join(geoms),
        assets_xml="\n    ".join(assets),
        tile_size=tile,
        num_levels=cols,
        params=params,
        spawns=spawns,
        goals=tuple(goals),
    )


def shifted(spec: TileSpec, dz: float) -> TileSpec:
    """The tile raised by ``dz`` m (surface, boxes, ramp and height field alike)."""
    ramp = None if spec.ramp is None else (*spec.ramp[:2], spec.ramp[2] + dz, spec.ramp[3] + dz)
    return TileSpec(
        surface=spec.surface + np.float32(dz),
        box_tops=None if spec.box_tops is None else spec.box_tops + np.float32(dz),
        ramp=ramp,
        hfield=None if spec.hfield is None else spec.hfield + dz,
    )


def build_course_map(
    cfg: TerrainConfig, tiles: list[tuple[str, int]], seed: int = 0
) -> tuple[TerrainMap, list[tuple[float, float, str]]]:
    """A long course: ``tiles`` (terrain, level) laid end to end along +x in one row, its
    centreline at y = tile_size / 2. Every (terrain, level) of the returned map spawns at
    the start of the first tile, with the ends of the tiles as waypoints along the
    centreline, so an env runs the course whatever it is assigned. Each (terrain, level)
    appears at most once (a height field is named after it). Also returns the
    segments (x start, x end, terrain), world m. Each tile is raised or lowered so that it
    starts, on the centreline, at the height where the tile before ends (off the centreline
    a rough tile's edge still differs by its noise). Falling is judged against the lowest
    walkable surface of the whole course (gap pits excluded)."""
    _validate(cfg, seed)
    unknown = [t for t, _ in tiles if t not in TERRAINS]
    if not tiles or unknown:
        raise ValueError(f"course tiles must be known terrains {TERRAINS}, got {unknown or tiles}")
    if len(set(tiles)) != len(tiles):
        raise ValueError(f"course tiles must be distinct (terrain, level) pairs, got {tiles}")
    cell = cfg.horizontal_scale
    n, b = to_cells(cfg.tile_size, cell), to_cells(BORDER, cell)
    tile = n * cell
    heights = np.zeros((len(tiles) * n + 2 * b, n + 2 * b), dtype=np.float32)
    specs = [tile_spec(cfg, name, lv, int(seed)) for name, lv in tiles]
    c = n // 2  # the centreline's cell column
    for k in range(1, len(specs)):  # each tile starts where the one before ends
        specs[k] = shifted(specs[k], float(specs[k - 1].surface[-1, c] - specs[k].surface[0, c]))
    for k, spec in enumerate(specs):
        heights[b + k * n : b + (k + 1) * n, b : b + n] = spec.surface
    grid = HeightGrid(heights, origin=(-b * cell, -b * cell), cell=cell)
    bottom = float(heights.min()) - FLOOR_MARGIN
    geoms = border_geoms(len(tiles) * tile, tile, b * cell, bottom)
    assets: list[str] = []
    for k, ((name, lv), spec) in enumerate(zip(tiles, specs, strict=True)):
        g, a = tile_geoms(spec, name, lv, (k * tile, 0.0), cell, bottom)
        geoms += g
        assets += a
    y = tile / 2
    start = np.array([0.5 * cfg.platform_size, y, 0.0])
    start[2] = grid.sample(start[:1], start[1:2])[0]
    wx = (np.arange(len(tiles)) + 1.0) * tile - GOAL_MARGIN
    wy = np.full_like(wx, y)
    points = np.stack([wx, wy, grid.sample(wx, wy).astype(np.float64)], axis=1)
    walkable = [s.surface.min() for (name, _), s in zip(tiles, specs, strict=True) if name != "gap"]
    shape = (len(TERRAINS), NUM_LEVELS)
    course = TerrainMap(
        grid=grid,
        geoms_xml="\n    ".join(geoms),
        assets_xml="\n    ".join(assets),
        tile_size=tile,
        num_levels=NUM_LEVELS,
        params=np.zeros(shape),
        spawns=np.broadcast_to(start, (*shape, 3)).copy(),
        goals=tuple(tuple(points.copy() for _ in range(NUM_LEVELS)) for _ in TERRAINS),
        fall_reference=np.full(shape, min(walkable, default=0.0), np.float32),
    )
    segments = [(k * tile, (k + 1) * tile, name) for k, (name, _) in enumerate(tiles)]
    return course, segments
