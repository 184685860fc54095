"""The terrains: one ``TerrainSpec`` per terrain in ``TERRAIN_SPECS``, and the tile builders.

A terrain's entry holds everything the rest of the system reads about it: its name, the
paper's label for it, the builder of its tile, the range its difficulty parameter spans over
the levels (a run's config may set another), whether it is a training task, how it is
walked (velocity commands from the tile centre, or a course from its start to waypoints),
whether its course has obstacles and pits, its colour and its place on the evaluation
course. The registry has one entry per name of
``common.tasks.TERRAINS``, in its order (ids are positions: training tasks first, one critic
head each, evaluation terrains after), and checks it on import; ``sim.terrain_map`` lays
the tiles out; ``evaluation.protocol`` groups the terrains by label.

A builder is ``(cfg, value, level, rng) -> TileSpec``: the tile of ``cfg.tile_size`` at
difficulty ``value`` (the level's point of the spec's range); ``rng`` is seeded by (map
seed, terrain name, level), so that adding a terrain redraws no other terrain's tiles.
Heights are in m, tile-local positions in m from the tile's lower corner.
"""

from __future__ import annotations

import functools
import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from common.tasks import NUM_LEVELS, TERRAINS, TRAIN_TASKS

if TYPE_CHECKING:
    from sim.config import TerrainConfig

FIRST_OBSTACLE = 1.0  # first obstacle this far after the start platform, m
OBSTACLE_END_MARGIN = 0.5  # no obstacle within this distance of the tile end, m
ROUGH_BLEND = 0.5  # rough noise fades in over this distance from the platform, m
ROUGH_OCTAVE2 = 0.35  # amplitude of the second (double-frequency) noise octave
SLAB_MARGIN = 0.02  # extra ramp-box thickness below the fill depth, m
RIM = 0.3  # width of the flush rim, at the border height 0, around a framed tile, m


# --------------------------------------------------------------------------- parameters


def level_value(bounds: tuple[float, float], level: int) -> float:
    """Linear curriculum value ``lo + (hi - lo) * level / (NUM_LEVELS - 1)``."""
    lo, hi = bounds
    return lo + (hi - lo) * level / (NUM_LEVELS - 1)


def to_cells(length: float, cell: float) -> int:
    """Length (m) rounded to a whole number of cells (halves round up)."""
    return math.floor(length / cell + 0.5 + 1e-9)


def obstacle_positions(cfg: TerrainConfig) -> np.ndarray:
    """Tile-local x of the course obstacles (gap centres / risers), m, rounded to cells [K]."""
    cell = cfg.horizontal_scale
    xs = []
    x = cfg.platform_size + FIRST_OBSTACLE
    while x < cfg.tile_size - OBSTACLE_END_MARGIN:
        xs.append(to_cells(x, cell) * cell)
        x += cfg.obstacle_spacing
    return np.asarray(xs, dtype=np.float64)


@dataclass
class TileSpec:
    """Tile-local description; cell ``(i, j)`` centre is at ``((i + .5) h, (j + .5) h)``.

    surface: [n, n] collision height at cell centres, m.
    box_tops: [n, n] tops of the axis-aligned boxes (merged into rectangles), or None.
    ramp: ``(x0, x1, z0, z1)``: plane from (x0, z0) to (x1, z1), or None.
    ramp_y: ``(y0, y1)``: the ramp's extent across the tile, m (None: the whole width).
    hfield: [nv, nv] height-field vertex heights indexed (x, y), m, or None.
    """

    surface: np.ndarray
    box_tops: np.ndarray | None = None
    ramp: tuple[float, float, float, float] | None = None
    ramp_y: tuple[float, float] | None = None
    hfield: np.ndarray | None = None


def _boxes_only(surface: np.ndarray) -> TileSpec:
    return TileSpec(surface=surface, box_tops=surface)


def platform_span(n: int, platform_cells: int) -> tuple[int, int]:
    """Cell range [a, b) of a platform centred in a tile of n cells."""
    a = (n - platform_cells) // 2
    return a, a + platform_cells


def stairs_surface(
    n: int, platform_cells: int, tread_cells: int, step: float, up: bool
) -> np.ndarray:
    """Pyramid stairs [n, n]: square rings of ``tread_cells`` around a centred platform,
    the outer ring at 0 so that the tile meets its neighbours flush.

    up: an inverted pyramid, the platform sunk ``rings * step`` and ring k at
    ``(k - rings) * step``. Otherwise a raised one, ring k at ``(rings - k) * step``.
    """
    a, b = platform_span(n, platform_cells)
    idx = np.arange(n)
    d1 = np.maximum(np.maximum(a - idx, idx - (b - 1)), 0)  # cells outside the platform
    dist = np.maximum(d1[:, None], d1[None, :])
    ring = (dist + tread_cells - 1) // max(tread_cells, 1)
    level = ring - ring.max() if up else ring.max() - ring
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
    by ``height``, ending at the border height 0: climb_up starts sunk ``K * height``,
    climb_down raised ``K * height``."""
    cells = _obstacle_cells(cfg)
    section = np.searchsorted(cells, np.arange(n), side="right")
    level = section - len(cells) if up else len(cells) - section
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


def rough_vertex_positions(cfg: TerrainConfig) -> np.ndarray:
    """Tile-local positions [nv] of the rough height field's vertices along either axis, m."""
    nv = max(to_cells(cfg.tile_size, cfg.rough_cell), 1) + 1
    return np.linspace(0.0, cfg.tile_size, nv)


def rough_noise(cfg: TerrainConfig, frequency: float, rng: np.random.Generator) -> np.ndarray:
    """Unscaled rough surface [nv, nv] (x, y) at ``rough_vertex_positions``: two octaves of
    value noise with lattice spacing ``100 / frequency`` m (the second at half of it, weight
    ``ROUGH_OCTAVE2``), 0 on the start platform (x in [0, platform], centred in y) and on the
    tile's edges, blended in over ``ROUGH_BLEND``."""
    v = rough_vertex_positions(cfg)
    spacing = 100.0 / frequency
    noise = value_noise(v, v, spacing, rng) + ROUGH_OCTAVE2 * value_noise(v, v, spacing / 2, rng)
    p = cfg.platform_size
    y0, y1 = 0.5 * (cfg.tile_size - p), 0.5 * (cfg.tile_size + p)
    dx = np.maximum(v - p, 0.0)[:, None]
    dy = np.maximum(np.maximum(y0 - v, v - y1), 0.0)[None, :]
    edge = np.minimum(v, cfg.tile_size - v)  # to the nearer tile edge, per axis
    fade = _smoothstep(edge[:, None] / ROUGH_BLEND) * _smoothstep(edge[None, :] / ROUGH_BLEND)
    return noise * _smoothstep(np.hypot(dx, dy) / ROUGH_BLEND) * fade


def rough_vertices(
    cfg: TerrainConfig, height: float, frequency: float, rng: np.random.Generator
) -> np.ndarray:
    """Height-field vertex heights [nv, nv] (x, y), m: ``rough_noise`` scaled to
    peak-to-peak exactly ``height``."""
    z = rough_noise(cfg, frequency, rng)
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


def normalised_vertices(vertices: np.ndarray) -> tuple[np.ndarray, float, float]:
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
    norm, lo, span = normalised_vertices(verts)
    verts = lo + norm * span
    c = (np.arange(n) + 0.5) * cfg.horizontal_scale
    return TileSpec(surface=hfield_surface(verts, cfg.tile_size, c, c), hfield=verts)


def slope_tile(cfg: TerrainConfig, n: int, angle_deg: float, up: bool) -> TileSpec:
    """Platform then a plane ramp along +x at ``angle_deg``, ending at the border height 0.

    up: platform sunk, ramp rising to 0. Down: platform raised, ramp falling to 0.
    The ramp stops short of the far rim, and its box must fill down to the platform's height
    without poking out of the tile or into its rim, which bounds its run: slope_up keeps a
    short top landing where a steep ramp would otherwise overhang the next tile (at 30 deg
    the ramp spans about 4.5 of the 5.7 m between the platform and the rim).
    """
    cell = cfg.horizontal_scale
    if angle_deg <= 0:
        return _boxes_only(np.zeros((n, n)))
    th = math.radians(angle_deg)
    s, tan = math.sin(th), math.tan(th)
    x0 = to_cells(cfg.platform_size, cell) * cell
    rim = to_cells(RIM, cell) * cell
    room = n * cell - rim - x0  # the ramp ends before the far rim
    if up:
        run = (room - SLAB_MARGIN * s) / (1 + s * s)
    else:
        run = min(room, (x0 - rim - SLAB_MARGIN * s) / (s * s))
    run_cells = max(math.floor(run / cell + 1e-9), 1)
    x1 = x0 + run_cells * cell
    rise = run_cells * cell * tan
    xc = (np.arange(n) + 0.5) * cell
    ramp = np.clip(xc - x0, 0.0, x1 - x0) * tan
    profile = ramp if up else rise - ramp
    tops = np.where(xc < x1, 0.0, rise) if up else np.where(xc < x0, rise, 0.0)
    z0, z1 = (0.0, rise) if up else (rise, 0.0)
    tile = TileSpec(
        surface=np.repeat(profile[:, None], n, axis=1),
        box_tops=np.repeat(tops[:, None], n, axis=1),
        ramp=(x0, x1, z0, z1),
    )
    return shifted(tile, -rise) if up else tile


def shifted(spec: TileSpec, dz: float) -> TileSpec:
    """The tile raised by ``dz`` m (surface, boxes, ramp and height field alike)."""
    ramp = None if spec.ramp is None else (*spec.ramp[:2], spec.ramp[2] + dz, spec.ramp[3] + dz)
    return TileSpec(
        surface=spec.surface + np.float32(dz),
        box_tops=None if spec.box_tops is None else spec.box_tops + np.float32(dz),
        ramp=ramp,
        ramp_y=spec.ramp_y,
        hfield=None if spec.hfield is None else spec.hfield + dz,
    )


def framed(spec: TileSpec, cell: float) -> TileSpec:
    """The tile inside a rim ``RIM`` wide at the border height 0 on all four sides, so that
    it meets its neighbours flush wherever its own surface does not reach 0 at its edge
    (a gap's pits, a climb's or a slope's start); the ramp stops short of the rim."""
    if spec.hfield is not None:
        raise ValueError("a height-field tile is not framed: it fades to 0 at its edges")
    rim = to_cells(RIM, cell)
    inner = np.zeros(spec.surface.shape, bool)
    inner[rim:-rim, rim:-rim] = True
    side = spec.surface.shape[1] * cell
    return TileSpec(
        surface=np.where(inner, spec.surface, 0.0),
        box_tops=None if spec.box_tops is None else np.where(inner, spec.box_tops, 0.0),
        ramp=spec.ramp,
        ramp_y=None if spec.ramp is None else (rim * cell, side - rim * cell),
        hfield=spec.hfield,
    )


def tile_cells(cfg: TerrainConfig) -> int:
    """Cells along a tile's side."""
    return to_cells(cfg.tile_size, cfg.horizontal_scale)


def flat_tile(cfg: TerrainConfig, value: float, level: int, rng: np.random.Generator) -> TileSpec:
    n = tile_cells(cfg)
    return _boxes_only(np.zeros((n, n)))


def stairs_tile(
    cfg: TerrainConfig, value: float, level: int, rng: np.random.Generator, up: bool
) -> TileSpec:
    cell, n = cfg.horizontal_scale, tile_cells(cfg)
    platform = to_cells(cfg.platform_size, cell)
    tread = max(to_cells(cfg.step_width, cell), 1)
    return _boxes_only(stairs_surface(n, platform, tread, value, up))


def gap_tile(cfg: TerrainConfig, value: float, level: int, rng: np.random.Generator) -> TileSpec:
    return _boxes_only(gap_surface(cfg, tile_cells(cfg), value))


def climb_tile(
    cfg: TerrainConfig, value: float, level: int, rng: np.random.Generator, up: bool
) -> TileSpec:
    return _boxes_only(climb_surface(cfg, tile_cells(cfg), value, up))


def rough_ground_tile(
    cfg: TerrainConfig, value: float, level: int, rng: np.random.Generator
) -> TileSpec:
    freq = level_value(cfg.rough_frequency, level)
    return rough_tile(cfg, tile_cells(cfg), value, freq, rng)


def ramp_tile(
    cfg: TerrainConfig, value: float, level: int, rng: np.random.Generator, up: bool
) -> TileSpec:
    return slope_tile(cfg, tile_cells(cfg), value, up)


# --------------------------------------------------------------------------- registry

Builder = Callable[["TerrainConfig", float, int, np.random.Generator], TileSpec]


@dataclass(frozen=True)
class TerrainSpec:
    """One terrain. ``difficulty`` is the range its parameter spans from level 0 to the last
    level, in the builder's unit (None: no parameter, flat); a run's config may set another
    (``env.terrain.difficulty.<name>``)."""

    name: str
    label: str  # the paper's label (its evaluation tables' columns)
    build: Builder
    difficulty: tuple[float, float] | None
    colour: str  # MJCF rgba
    train: bool = True  # a training task: a curriculum, a reward column, a critic head
    point_tracking: bool = False  # a course from its start to waypoints (else velocity
    # commands from the tile centre)
    obstacles: bool = False  # waypoints on the landings between the course's obstacles
    pits: bool = False  # pits ``floor_depth`` below its surface: falls count from the surface
    on_grid: bool = False  # its parameter is a width, realised in whole grid cells
    rim: bool = False  # framed by a flush rim on the training map (``framed``): its surface
    # does not reach the border height 0 along every edge by itself
    course: int | None = None  # its place on the evaluation course after the flat start
    # (None: not on it; ``evaluation.course``)
    course_label: str = ""  # its label on the evaluation course (default: ``label``)


_up, _down = {"up": True}, {"up": False}
TERRAIN_SPECS: tuple[TerrainSpec, ...] = (
    TerrainSpec("flat", "F", flat_tile, None, "0.55 0.58 0.62 1"),
    # step height, m
    TerrainSpec("ascend", "A", functools.partial(stairs_tile, **_up), (0.02, 0.22),
                "0.62 0.55 0.45 1"),
    TerrainSpec("descend", "D", functools.partial(stairs_tile, **_down), (0.02, 0.22),
                "0.52 0.47 0.40 1", course=1, course_label="A+D"),  # a pyramid: up, then down
    # gap width, m
    TerrainSpec("gap", "G", gap_tile, (0.05, 0.50), "0.45 0.55 0.62 1", point_tracking=True,
                obstacles=True, pits=True, on_grid=True, rim=True, course=2),
    # obstacle height, m
    TerrainSpec("climb_up", "CU", functools.partial(climb_tile, **_up), (0.05, 0.50),
                "0.60 0.50 0.55 1", point_tracking=True, obstacles=True, rim=True, course=3),
    TerrainSpec("climb_down", "CD", functools.partial(climb_tile, **_down), (0.05, 0.50),
                "0.52 0.43 0.48 1", point_tracking=True, obstacles=True, rim=True, course=4),
    # evaluation only, never trained on. Rough: peak-to-peak height, m; slopes: degrees
    TerrainSpec("rough", "R*", rough_ground_tile, (0.12, 0.58), "0.45 0.58 0.45 1",
                train=False, point_tracking=True, course=7),
    TerrainSpec("slope_up", "SL*", functools.partial(ramp_tile, **_up), (0.0, 30.0),
                "0.62 0.60 0.45 1", train=False, point_tracking=True, rim=True, course=5,
                course_label="SL* up"),
    TerrainSpec("slope_down", "SL*", functools.partial(ramp_tile, **_down), (0.0, 30.0),
                "0.55 0.52 0.38 1", train=False, point_tracking=True, rim=True, course=6,
                course_label="SL* down"),
)  # fmt: skip
BORDER_COLOUR = "0.40 0.42 0.45 1"


def _check_registry(specs: tuple[TerrainSpec, ...]) -> None:
    """One spec per terrain of ``common.tasks``, in its order, trained where it is a task."""
    names = tuple(s.name for s in specs)
    if names != TERRAINS:
        raise ValueError(f"terrain specs {names} must be common.tasks.TERRAINS {TERRAINS}")
    trained = tuple(s.name for s in specs if s.train)
    if trained != TRAIN_TASKS:
        raise ValueError(f"training terrains {trained} must be common.tasks.TRAIN_TASKS")
    for spec in specs:
        if spec.difficulty is not None and not spec.difficulty[0] <= spec.difficulty[1]:
            raise ValueError(f"terrain {spec.name!r}: difficulty range {spec.difficulty}")


_check_registry(TERRAIN_SPECS)


def level_parameter(cfg: TerrainConfig, spec: TerrainSpec, level: int) -> float:
    """The level's realised parameter: the point of the terrain's range in ``cfg`` (its
    spec's where ``cfg`` has none; m, or deg for slopes), rounded to the grid cell where
    ``on_grid``; 0.0 for a terrain without one."""
    if spec.difficulty is None:
        return 0.0
    value = level_value(cfg.difficulty.get(spec.name, spec.difficulty), level)
    if spec.on_grid:
        cell = cfg.horizontal_scale
        return to_cells(value, cell) * cell
    return value


def tile_rng(seed: int, name: str, level: int) -> np.random.Generator:
    """The random stream of one tile: map seed, terrain name (not its position) and level."""
    return np.random.default_rng([seed, zlib.crc32(name.encode()), level])


def tile_spec(cfg: TerrainConfig, spec: TerrainSpec, level: int, seed: int) -> TileSpec:
    """Tile-local surface and collision description of one (terrain, level) tile."""
    rng = tile_rng(seed, spec.name, level)
    return spec.build(cfg, level_parameter(cfg, spec, level), level, rng)
