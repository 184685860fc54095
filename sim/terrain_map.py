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

from common.tasks import TERRAINS
from sim.config import TerrainConfig
from sim.height_grid import HeightGrid
from sim.terrains import (
    BORDER_COLOUR,
    NUM_LEVELS,
    RIM,
    SLAB_MARGIN,
    TERRAIN_SPECS,
    TerrainSpec,
    TileSpec,
    framed,
    level_parameter,
    normalised_vertices,
    obstacle_positions,
    platform_span,
    shifted,
    tile_spec,
    to_cells,
)

SPEC = {s.name: s for s in TERRAIN_SPECS}

BORDER = 3.0  # flat margin around the map, m
GOAL_MARGIN = 0.5  # goal this far before the tile end, m
FLOOR_MARGIN = 0.5  # box bottoms this far below the lowest surface, m


# --------------------------------------------------------------------------- course


def course_waypoints_x(cfg: TerrainConfig, spec: TerrainSpec) -> np.ndarray:
    """Tile-local x of the waypoints, m [K]: landings midway between consecutive obstacles
    for terrains with obstacles, then the goal at ``tile_size - GOAL_MARGIN``."""
    goal = cfg.tile_size - GOAL_MARGIN
    if not spec.obstacles:
        return np.array([goal])
    obs = obstacle_positions(cfg)
    mids = 0.5 * (obs[:-1] + obs[1:])
    return np.append(mids[mids < goal], goal)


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
    ramp: tuple[float, float, float, float],
    ox: float,
    oy: float,
    span: tuple[float, float],
    rgba: str,
) -> str:
    """Rotated box whose top face is the ramp plane over tile-local y in ``span``; thick
    enough to fill down to height ``min(z0, z1)`` under the whole ramp."""
    x0, x1, z0, z1 = ramp
    y0, width = span[0], span[1] - span[0]
    run, rise = x1 - x0, z1 - z0
    alpha = math.atan2(rise, run)
    thick = run * abs(math.sin(alpha)) + SLAB_MARGIN
    normal = (-math.sin(alpha), math.cos(alpha))
    cx = ox + 0.5 * (x0 + x1) - 0.5 * thick * normal[0]
    cz = 0.5 * (z0 + z1) - 0.5 * thick * normal[1]
    size = (0.5 * math.hypot(run, rise), 0.5 * width, 0.5 * thick)
    quat = (math.cos(-alpha / 2), 0.0, math.sin(-alpha / 2), 0.0)
    return (
        f'<geom type="box" pos="{_vec((cx, oy + y0 + 0.5 * width, cz))}" size="{_vec(size)}" '
        f'quat="{_vec(quat)}" rgba="{rgba}"/>'
    )


def hfield_xml(
    name: str, vertices: np.ndarray, ox: float, oy: float, side: float, bottom: float, rgba: str
) -> tuple[str, str]:
    """(asset, geom) MJCF for a square height field with lower corner (ox, oy).

    MuJoCo rescales ``elevation`` to [0, 1] by its min and max, lists rows from +y down to -y,
    and places the surface at ``pos_z + elevation * size[2]`` above a base ``size[3]`` deep.
    """
    norm, lo, span = normalised_vertices(vertices)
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
        f'pos="{_vec((ox + half, oy + half, lo))}" rgba="{rgba}"/>'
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
    rgba = SPEC[terrain].colour
    geoms: list[str] = []
    assets: list[str] = []
    if spec.box_tops is not None:
        for i0, i1, j0, j1, top in merge_rectangles(spec.box_tops):
            xs = (ox + i0 * cell, ox + i1 * cell)
            ys = (oy + j0 * cell, oy + j1 * cell)
            geoms.append(box_xml(*xs, *ys, top, bottom, rgba))
    side = spec.surface.shape[0] * cell
    if spec.ramp is not None:
        geoms.append(ramp_xml(spec.ramp, ox, oy, spec.ramp_y or (0.0, side), rgba))
    if spec.hfield is not None:
        asset, geom = hfield_xml(f"{terrain}_{level}", spec.hfield, ox, oy, side, bottom, rgba)
        assets.append(asset)
        geoms.append(geom)
    return geoms, assets


def border_geoms(width: float, depth: float, margin: float, bottom: float) -> list[str]:
    """Four flat boxes (top 0) framing the map [0, width] x [0, depth] by ``margin``."""
    m, rgba = margin, BORDER_COLOUR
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
    spawns: np.ndarray = field(repr=False)  # [num_terrains, num_levels, 3] spawn points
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
        """Spawn point on the start platform and its surface height, world m [3]."""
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
    """Tile-local spawn point, m: the platform centre for velocity tasks; for a course, the
    middle of its start platform (between the tile's rim, if it has one, and the platform's
    end)."""
    cell = cfg.horizontal_scale
    n, p = to_cells(cfg.tile_size, cell), to_cells(cfg.platform_size, cell)
    a, b = platform_span(n, p)
    yc = 0.5 * (a + b) * cell
    start = 0.5 * ((to_cells(RIM, cell) if SPEC[terrain].rim else 0) + p) * cell
    return (start, yc) if SPEC[terrain].point_tracking else (yc, yc)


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
    for t, terrain in enumerate(TERRAIN_SPECS):
        for lv in range(cols):
            spec = tile_spec(cfg, terrain, lv, int(seed))
            spec = framed(spec, cell) if terrain.rim else spec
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
        wx_local = course_waypoints_x(cfg, TERRAIN_SPECS[t])
        sx, sy = _spawn_local(cfg, name)
        row_goals = []
        for lv in range(cols):
            origin = (lv * tile, t * tile)
            g, a = tile_geoms(specs[t, lv], name, lv, origin, cell, bottom)
            geoms += g
            assets += a
            params[t, lv] = level_parameter(cfg, TERRAIN_SPECS[t], lv)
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


def build_course_map(
    cfg: TerrainConfig, tiles: list[tuple[str, int]], seed: int = 0
) -> tuple[TerrainMap, list[tuple[float, float, str]]]:
    """A long course: ``tiles`` (terrain, level) laid end to end along +x in one row, its
    centreline at y = tile_size / 2. Every (terrain, level) of the returned map spawns at
    the start of the first tile, with the ends of the tiles as waypoints along the
    centreline, so an env runs the course whatever it is assigned. Each (terrain, level)
    appears at most once (a height field is named after it). Also returns the
    segments (x start, x end, terrain), world m. Each tile is raised or lowered so that it
    starts at the height where the tile before ends (every tile's start and end edges are
    level across its width). Falling is judged against the lowest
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
    specs = [tile_spec(cfg, SPEC[name], lv, int(seed)) for name, lv in tiles]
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
    walkable = [
        s.surface.min() for (name, _), s in zip(tiles, specs, strict=True) if not SPEC[name].pits
    ]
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
