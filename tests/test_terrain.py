"""Terrain map: curriculum parameters measured from the height grid, and agreement of the
grid with the MuJoCo collision geometry (vertical rays)."""

from __future__ import annotations

import math
from itertools import pairwise

import mujoco
import numpy as np
import pytest

from common.tasks import NUM_LEVELS, TERRAINS
from evaluation.course import course_tiles
from sim.config import TerrainConfig
from sim.go1 import scene_xml
from sim.height_grid import HeightGrid
from sim.terrain_map import BORDER, TerrainMap, build_course_map, build_terrain_map
from sim.terrains import (
    RIM,
    ROUGH_BLEND,
    ROUGH_OCTAVE2,
    TERRAIN_SPECS,
    level_value,
    rough_noise,
    rough_vertex_positions,
    tile_rng,
    value_noise,
)

CFG = TerrainConfig()
MAP_SEED = 0
CELL = CFG.horizontal_scale
TID = {name: i for i, name in enumerate(TERRAINS)}
LEVELS = range(NUM_LEVELS)
OBSTACLES_X = (3.0, 5.0, 7.0)  # platform 2 m + 1 m, then every 2 m while < 7.5 m
PAPER = {
    "ascend": (0.02, 0.22),
    "descend": (0.02, 0.22),
    "gap": (0.05, 0.50),
    "climb_up": (0.05, 0.50),
    "climb_down": (0.05, 0.50),
    "rough": (0.12, 0.58),
    "slope_up": (0.0, 30.0),
    "slope_down": (0.0, 30.0),
}


@pytest.fixture(scope="module")
def tm() -> TerrainMap:
    return build_terrain_map(CFG, seed=MAP_SEED)


@pytest.fixture(scope="module")
def model(tm: TerrainMap) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(scene_xml(tm.geoms_xml, 0, extra_assets=tm.assets_xml))


def tile(tm: TerrainMap, name: str, level: int) -> np.ndarray:
    """Grid heights of one tile [n, n] (x, y)."""
    ox, oy = tm.tile_origin(TID[name], level)
    x0, _, y0, _ = tm.grid.extent
    i, j = round((ox - x0) / CELL), round((oy - y0) / CELL)
    n = round(tm.tile_size / CELL)
    return tm.grid.heights[i : i + n, j : j + n]


def runs(profile: np.ndarray, tol: float = 1e-6) -> list[tuple[int, int, float]]:
    """Constant stretches of a 1-D profile: (start, stop, height)."""
    cuts = np.flatnonzero(np.abs(np.diff(profile)) > tol) + 1
    edges = np.concatenate(([0], cuts, [len(profile)]))
    return [(int(a), int(b), float(profile[a])) for a, b in pairwise(edges)]


def centreline(tm: TerrainMap, name: str, level: int) -> np.ndarray:
    """Heights along +x through the middle of the tile [n]."""
    t = tile(tm, name, level)
    return t[:, t.shape[1] // 2]


def inner(t: np.ndarray) -> np.ndarray:
    """A framed tile's cells inside its rim [n - 2r, n - 2r]."""
    r = round(RIM / CELL)
    return t[r:-r, r:-r]


FLUSH = 0.03  # m: the largest step allowed where two tiles (or a tile and the border) meet


def junction_steps(heights: np.ndarray, b: int, n: int, rows: int, cols: int) -> np.ndarray:
    """Largest height step across each tile's four edges [rows, cols] (m), between its edge
    cells and the cells just outside: tile (row, col) spans cells [b + col n, b + (col+1) n)
    along x and [b + row n, ...) along y of ``heights`` [x, y]."""
    out = np.zeros((rows, cols))
    for r in range(rows):
        for c in range(cols):
            i0, i1, j0, j1 = b + c * n, b + (c + 1) * n, b + r * n, b + (r + 1) * n
            h = heights.astype(np.float64)
            steps = (
                np.abs(h[i0, j0:j1] - h[i0 - 1, j0:j1]), np.abs(h[i1 - 1, j0:j1] - h[i1, j0:j1]),
                np.abs(h[i0:i1, j0] - h[i0:i1, j0 - 1]), np.abs(h[i0:i1, j1 - 1] - h[i0:i1, j1]),
            )  # fmt: skip
            out[r, c] = max(float(s.max()) for s in steps)
    return out


def test_every_tile_meets_its_neighbours_and_the_border_flush(tm: TerrainMap) -> None:
    """No step over a few centimetres where tiles meet, on any terrain at any level: a robot
    walks off its tile onto the next one (or the border) without meeting a cliff."""
    n, b = round(tm.tile_size / CELL), round(BORDER / CELL)
    steps = junction_steps(tm.grid.heights, b, n, len(TERRAINS), NUM_LEVELS)
    cliffs = {f"{TERRAINS[t]} level {lv}": round(float(steps[t, lv]), 3)
              for t, lv in zip(*np.nonzero(steps > FLUSH), strict=True)}  # fmt: skip
    assert not cliffs, f"steps over {FLUSH} m at tile edges: {cliffs}"


@pytest.mark.parametrize("level", [0, 2, 5])
def test_the_course_tiles_meet_flush(level: int) -> None:
    """Along the evaluation course each tile starts where the one before ends, across the
    whole width of the junction, not only on the centreline."""
    tiles = course_tiles(level)
    course, _ = build_course_map(CFG, tiles, seed=0)
    n, b = round(course.tile_size / CELL), round(BORDER / CELL)
    h = course.grid.heights.astype(np.float64)
    steps = [float(np.abs(h[b + k * n] - h[b + k * n - 1]).max()) for k in range(1, len(tiles))]
    cliffs = {f"{tiles[k - 1][0]} -> {tiles[k][0]}": round(s, 3)
              for k, s in enumerate(steps, start=1) if s > FLUSH}  # fmt: skip
    assert not cliffs, f"steps over {FLUSH} m between course tiles: {cliffs}"


def test_framed_tiles_keep_a_flush_rim(tm: TerrainMap) -> None:
    r = round(RIM / CELL)
    for spec in TERRAIN_SPECS:
        if not spec.rim:
            continue
        for lv in LEVELS:
            t = tile(tm, spec.name, lv)
            rim = np.concatenate([t[:r].ravel(), t[-r:].ravel(), t[:, :r].ravel(),
                                  t[:, -r:].ravel()])  # fmt: skip
            assert np.abs(rim).max() == 0.0, (spec.name, lv)


def test_parameters_are_linear_over_the_paper_ranges(tm: TerrainMap) -> None:
    for name, (lo, hi) in PAPER.items():
        for lv in LEVELS:
            want = lo + (hi - lo) * lv / (NUM_LEVELS - 1)
            tol = CELL / 2 + 1e-9 if name == "gap" else 1e-9
            assert abs(tm.parameter(TID[name], lv) - want) <= tol, (name, lv)
    assert all(tm.parameter(TID["flat"], lv) == 0.0 for lv in LEVELS)
    assert tm.parameter(TID["gap"], 5) == pytest.approx(0.50)


def test_grid_covers_map_and_flat_border(tm: TerrainMap) -> None:
    x0, x1, y0, y1 = tm.grid.extent
    w, d = NUM_LEVELS * tm.tile_size, len(TERRAINS) * tm.tile_size
    assert (x0, y0) == pytest.approx((-3.0, -3.0))
    assert (x1, y1) == pytest.approx((w + 3.0, d + 3.0))
    assert tm.grid.heights.dtype == np.float32
    b = round(3.0 / CELL)
    h = tm.grid.heights
    for strip in (h[:b], h[-b:], h[:, :b], h[:, -b:]):
        assert np.all(strip == 0.0)
    assert np.all(tile(tm, "flat", 3) == 0.0)


@pytest.mark.parametrize("name", ["ascend", "descend"])
def test_stairs_step_height_and_tread(tm: TerrainMap, name: str) -> None:
    sign = 1.0 if name == "ascend" else -1.0
    for lv in LEVELS:
        step = tm.parameter(TID[name], lv)
        t = tile(tm, name, lv)
        n = t.shape[0]
        for profile in (t[n // 2 :, n // 2], t[: n // 2, n // 2][::-1], t[n // 2, n // 2 :]):
            r = runs(profile)
            assert (r[0][1] - r[0][0]) * CELL == pytest.approx(CFG.platform_size / 2, abs=0.01)
            heights = np.array([h for _, _, h in r])
            np.testing.assert_allclose(np.diff(heights), sign * step, atol=1e-3)
            treads = np.array([(b - a) * CELL for a, b, _ in r[1:]])
            np.testing.assert_allclose(treads, CFG.step_width, atol=0.01)
        # square rings: the ring height along the diagonal matches the axis
        diag = np.array([t[n // 2 + k, n // 2 + k] for k in range(n // 2)])
        np.testing.assert_allclose(diag, t[n // 2 :, n // 2], atol=1e-6)


def test_gap_width_and_depth(tm: TerrainMap) -> None:
    for lv in LEVELS:
        width = tm.parameter(TID["gap"], lv)
        nominal = PAPER["gap"][0] + (PAPER["gap"][1] - PAPER["gap"][0]) * lv / (NUM_LEVELS - 1)
        t = inner(tile(tm, "gap", lv))
        assert np.all(t == t[:, :1]), "pits span the tile inside its rim"
        t = tile(tm, "gap", lv)
        c = t.shape[1] // 2
        pits = [(a, b) for a, b, h in runs(t[:, c]) if h < 0]
        assert len(pits) == len(OBSTACLES_X)
        for (a, b), xc in zip(pits, OBSTACLES_X, strict=True):
            assert (b - a) * CELL == pytest.approx(width, abs=1e-6)
            assert abs((b - a) * CELL - nominal) <= 0.01 + 1e-9
            assert 0.5 * (a + b) * CELL == pytest.approx(xc, abs=CELL)
            assert t[a, c] == pytest.approx(-CFG.floor_depth, abs=1e-6)
            assert t[a - 1, c] == 0.0 and t[b, c] == 0.0


@pytest.mark.parametrize("name", ["climb_up", "climb_down"])
def test_climb_riser_heights(tm: TerrainMap, name: str) -> None:
    sign = 1.0 if name == "climb_up" else -1.0
    for lv in LEVELS:
        h = tm.parameter(TID[name], lv)
        t = inner(tile(tm, name, lv))
        assert np.all(t == t[:, :1])
        rim = round(RIM / CELL)
        r = runs(centreline(tm, name, lv)[rim:])
        np.testing.assert_allclose(np.diff([z for _, _, z in r]), sign * h, atol=1e-3)
        risers = [(rim + a) * CELL for a, _, _ in r[1:]]
        np.testing.assert_allclose(risers, OBSTACLES_X, atol=CELL)
        # both climbs end at the border height; they start 3 risers below or above it
        assert r[-1][2] == pytest.approx(0.0, abs=1e-6)
        assert r[0][2] == pytest.approx(-3 * sign * h, abs=1e-6)


@pytest.mark.parametrize("name", ["slope_up", "slope_down"])
def test_slope_incline(tm: TerrainMap, name: str) -> None:
    for lv in LEVELS:
        deg = tm.parameter(TID[name], lv)
        t = inner(tile(tm, name, lv)).astype(np.float64)
        assert np.allclose(t, t[:, :1], atol=1e-6)
        rim = round(RIM / CELL)
        p = centreline(tm, name, lv).astype(np.float64)
        assert p[-1] == 0.0, "the slope ends at the border height"
        p = p[rim:]
        platform = p[: round(CFG.platform_size / CELL) - rim]
        assert np.ptp(platform) == 0.0
        if deg == 0.0:
            assert np.ptp(p) == 0.0
            continue
        d = np.diff(p)
        ramp = np.flatnonzero((np.abs(d[1:]) > 1e-6) & (np.abs(d[:-1]) > 1e-6)) + 1
        assert len(ramp) * CELL > 4.0, "the ramp covers most of the course"
        x = (ramp + 0.5) * CELL
        slope = np.polyfit(x, p[ramp], 1)[0]
        measured = math.degrees(math.atan(abs(slope)))
        assert measured == pytest.approx(deg, abs=0.5)
        assert (slope > 0) == (name == "slope_up")


def rough_slope_bound(frequency: float) -> float:
    """An upper bound on the slope along either axis of the unscaled rough surface, from its
    construction: each octave of cosine-interpolated value noise over a lattice in [-1, 1]
    changes by at most 2 over a lattice spacing s with a weight whose slope peaks at pi / (2 s),
    so by at most pi / s (the second octave: weight a, spacing s / 2); the noise stays within
    1 + a, and the two fades (platform, tile edge) are smoothsteps over ROUGH_BLEND, each of slope
    at most 1.5 / ROUGH_BLEND. Loose (where the fades act, the noise rarely peaks); the tight
    bound is the lattice term alone, where neither fade acts (``unfaded``)."""
    s = 100.0 / frequency
    return math.pi / s * (1 + 2 * ROUGH_OCTAVE2) + (1 + ROUGH_OCTAVE2) * 2 * 1.5 / ROUGH_BLEND


@pytest.mark.parametrize("spacing", [0.5, 2.5, 5.6])
def test_value_noise_stays_in_its_lattice_range_and_slope(spacing: float) -> None:
    xs = np.linspace(0.0, 20 * spacing, 801)
    for seed in range(5):
        v = value_noise(xs, xs, spacing, np.random.default_rng(seed))
        assert v.min() >= -1.0 and v.max() <= 1.0 and np.ptp(v) > 1.0
        for g in np.gradient(v, xs[1] - xs[0]):  # smooth: no step between samples
            assert np.abs(g).max() <= math.pi / spacing * (1 + 1e-9)


def unfaded(x: np.ndarray, margin: float) -> np.ndarray:
    """Bool [len(x), len(x)]: tile-local points (x by x, m) more than ``ROUGH_BLEND +
    margin`` from the start platform and from the tile's edges, where the rough noise acts
    unfaded (the margin covers the points a slope there is computed from)."""
    p, size, far = CFG.platform_size, CFG.tile_size, ROUGH_BLEND + margin
    dx = np.maximum(x - p, 0.0)[:, None]
    dy = np.maximum(np.abs(x - 0.5 * size) - 0.5 * p, 0.0)[None, :]
    edge = np.minimum(x, size - x)
    return (np.hypot(dx, dy) >= far) & (edge[:, None] >= far) & (edge[None, :] >= far)


def lattice_slope_bound(frequency: float) -> float:
    """The unfaded noise's slope bound along either axis: the lattice term of
    ``rough_slope_bound``."""
    return math.pi * frequency / 100.0 * (1 + 2 * ROUGH_OCTAVE2)


def test_rough_noise_slope_is_bounded_by_its_lattice_and_blend() -> None:
    v = rough_vertex_positions(CFG)
    h = v[1]
    inner = unfaded(v, h)  # central differences reach one vertex out
    for lv in LEVELS:
        frequency = level_value(CFG.rough_frequency, lv)
        lattice = lattice_slope_bound(frequency)
        for seed in range(5):
            z = rough_noise(CFG, frequency, np.random.default_rng(seed))
            slopes = np.abs(np.gradient(z, h))
            assert slopes.max() <= rough_slope_bound(frequency), (lv, seed)
            assert slopes[:, inner].max() <= lattice * (1 + 1e-9), (lv, seed)


def test_rough_height_and_flat_platform(tm: TerrainMap) -> None:
    n_plat = round(CFG.platform_size / CELL)
    for lv in LEVELS:
        t = tile(tm, "rough", lv)
        n = t.shape[0]
        height = tm.parameter(TID["rough"], lv)
        assert np.ptp(t) == pytest.approx(height, rel=0.05, abs=0.01)
        platform = t[:n_plat, (n - n_plat) // 2 : (n + n_plat) // 2]
        assert np.abs(platform).max() < 1e-5
        # no spikes: the map's slope is the noise's, scaled to the level's height (the
        # surface between vertices is their linear interpolation, its slopes theirs)
        frequency = level_value(CFG.rough_frequency, lv)
        noise = rough_noise(CFG, frequency, tile_rng(MAP_SEED, "rough", lv))
        scale = height / np.ptp(noise)
        slopes = np.abs(np.gradient(t.astype(np.float64), CELL))
        assert slopes.max() <= scale * rough_slope_bound(frequency) + 1e-4, lv
        centres = (np.arange(n) + 0.5) * CELL  # a cell's slope reaches a vertex beyond its own
        inner = unfaded(centres, CELL + 2 * CFG.rough_cell)
        assert slopes[:, inner].max() <= scale * lattice_slope_bound(frequency) + 1e-4, lv
    assert not np.allclose(tile(tm, "rough", 0), tile(tm, "rough", 5) * 0.12 / 0.58)


def test_vertical_rays_hit_the_grid_height(tm: TerrainMap, model: mujoco.MjModel) -> None:
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    rng = np.random.default_rng(7)
    pts = []
    for t in range(len(TERRAINS)):
        for lv in LEVELS:
            ox, oy = tm.tile_origin(t, lv)
            pts.append(rng.uniform((ox, oy), (ox + tm.tile_size, oy + tm.tile_size), (60, 2)))
    x0, x1, y0, y1 = tm.grid.extent
    pts.append(rng.uniform((x0, y0), (x1, y1), (300, 2)))
    pts = np.concatenate(pts)
    down = np.array([0.0, 0.0, -1.0])
    geom = np.zeros(1, np.int32)
    hit = np.array(
        [10.0 - mujoco.mj_ray(model, data, np.array([x, y, 10.0]), down, None, 1, -1, geom)
         for x, y in pts]
    )  # fmt: skip
    want = tm.grid.sample(pts[:, 0], pts[:, 1])
    assert np.all(hit < 10.5), "every ray hits terrain"
    err = np.abs(hit - want)
    assert err.max() <= 0.01, pts[np.argmax(err)]


def _geoms_per_tile(tm: TerrainMap, model: mujoco.MjModel) -> np.ndarray:
    """Number of geoms whose centre lies in each tile [num_terrains, num_levels]."""
    counts = np.zeros((len(TERRAINS), NUM_LEVELS), dtype=int)
    for x, y, _ in model.geom_pos:
        col, row = int(x // tm.tile_size), int(y // tm.tile_size)
        if 0 <= x and 0 <= y and col < NUM_LEVELS and row < len(TERRAINS):
            counts[row, col] += 1
    return counts


def test_geometry_is_compact(tm: TerrainMap, model: mujoco.MjModel) -> None:
    counts = _geoms_per_tile(tm, model)
    rings = math.ceil((tm.tile_size - CFG.platform_size) / 2 / CFG.step_width)
    k = len(OBSTACLES_X)
    assert np.all(counts[TID["flat"]] == 1)
    assert np.all(counts[TID["ascend"]] <= 4 * rings + 1)
    assert np.all(counts[TID["descend"]] <= 4 * rings + 1)
    # framed tiles: the back rim, two side strips, the sections inside (the last one merged
    # with the far rim where both are at 0); a gap's pits each split the strips they cross
    assert np.all(counts[TID["gap"]] == 4 * k + 1)
    assert np.all(counts[TID["climb_up"]] == k + 4)
    assert np.all(counts[TID["climb_down"]] == k + 4)
    assert np.all(counts[TID["rough"]] == 1)
    assert np.all(counts[TID["slope_up"]] <= 7)
    assert np.all(counts[TID["slope_down"]] <= 7)
    assert model.ngeom == counts.sum() + 4  # plus the border frame
    assert model.nhfield == NUM_LEVELS
    types = model.geom_type
    assert np.sum(types == mujoco.mjtGeom.mjGEOM_HFIELD) == NUM_LEVELS
    assert np.all((model.geom_contype == 0) & (model.geom_conaffinity == 1))


def test_spawn_point_is_on_the_platform(tm: TerrainMap) -> None:
    velocity = {s.name for s in TERRAIN_SPECS if not s.point_tracking}
    assert {"flat", "ascend", "descend"} <= velocity  # the paper's velocity-command tasks
    assert not velocity & {"gap", "climb_up", "climb_down", "rough", "slope_up", "slope_down"}
    for t, name in enumerate(TERRAINS):
        for lv in LEVELS:
            sp = tm.spawn_point(t, lv)
            ox, oy = tm.tile_origin(t, lv)
            lx, ly = sp[0] - ox, sp[1] - oy
            centred = not TERRAIN_SPECS[t].point_tracking  # velocity tasks: the tile centre
            rim = RIM if TERRAIN_SPECS[t].rim else 0.0
            start = (rim + CFG.platform_size) / 2  # between the rim and the platform's end
            assert lx == pytest.approx(tm.tile_size / 2 if centred else start)
            assert ly == pytest.approx(tm.tile_size / 2)
            r = np.linspace(-0.8, 0.8, 11)
            xs, ys = np.meshgrid(sp[0] + r, sp[1] + r)
            around = tm.grid.sample(xs, ys)
            assert np.abs(around - sp[2]).max() < 1e-5, (name, lv)


def test_waypoints_follow_the_course(tm: TerrainMap) -> None:
    goal_x = tm.tile_size - 0.5
    for t, name in enumerate(TERRAINS):
        for lv in LEVELS:
            wp = tm.waypoints(t, lv)
            ox, oy = tm.tile_origin(t, lv)
            assert wp.ndim == 2 and wp.shape[1] == 3
            assert wp[-1, 0] - ox == pytest.approx(goal_x)
            np.testing.assert_allclose(wp[:, 1], oy + tm.tile_size / 2)
            np.testing.assert_allclose(wp[:, 2], tm.grid.sample(wp[:, 0], wp[:, 1]), atol=1e-6)
            if name not in ("gap", "climb_up", "climb_down"):
                assert len(wp) == 1
                continue
            assert len(wp) == len(OBSTACLES_X)
            xs = np.concatenate(([tm.spawn_point(t, lv)[0]], wp[:, 0])) - ox
            assert np.all(np.diff(xs) > 0)
            profile = centreline(tm, name, lv)
            for a, b, obstacle in zip(xs[:-1], xs[1:], OBSTACLES_X, strict=True):
                assert a < obstacle < b
                seg = profile[round(a / CELL) : round(b / CELL)]
                assert len(runs(seg)) >= 2, "an obstacle between consecutive points"


@pytest.mark.parametrize(
    ("terrain", "level", "match"),
    [(-1, 0, "terrain"), (len(TERRAINS), 0, "terrain"), (0, -1, "level"),
     (0, NUM_LEVELS, "level"), (1.5, 0, "terrain"), (0, 2.0, "level")],
)  # fmt: skip
def test_invalid_ids_and_levels_raise(tm: TerrainMap, terrain, level, match: str) -> None:
    for method in (tm.tile_origin, tm.spawn_point, tm.waypoints, tm.parameter):
        with pytest.raises(ValueError, match=match):
            method(terrain, level)


def test_invalid_seed_raises() -> None:
    with pytest.raises(ValueError, match="seed"):
        build_terrain_map(CFG, seed=-1)


def test_deterministic_for_a_seed(tm: TerrainMap) -> None:
    again = build_terrain_map(CFG, seed=0)
    np.testing.assert_array_equal(again.grid.heights, tm.grid.heights)
    assert again.geoms_xml == tm.geoms_xml and again.assets_xml == tm.assets_xml
    other = build_terrain_map(CFG, seed=1)
    assert not np.array_equal(tile(other, "rough", 2), tile(tm, "rough", 2))
    np.testing.assert_array_equal(tile(other, "ascend", 2), tile(tm, "ascend", 2))


def test_block_bounds_cover_every_cell_including_a_ragged_edge() -> None:
    h = np.random.default_rng(0).normal(size=(21, 10)).astype(np.float32)
    lo, hi = HeightGrid(h, origin=(0.0, 0.0), cell=0.02).blocks(4)
    assert lo.shape == hi.shape == (6, 3)
    for i in range(6):
        for j in range(3):
            win = h[4 * i : 4 * i + 4, 4 * j : 4 * j + 4]
            assert (lo[i, j], hi[i, j]) == (win.min(), win.max())


# --- registry -------------------------------------------------------------------------------


def test_every_terrain_but_flat_has_a_difficulty_range_and_the_config_takes_it() -> None:
    from sim.terrains import TERRAIN_SPECS

    assert tuple(s.name for s in TERRAIN_SPECS) == TERRAINS
    assert {s.name for s in TERRAIN_SPECS if s.difficulty is None} == {"flat"}
    assert CFG.difficulty == {s.name: s.difficulty for s in TERRAIN_SPECS if s.difficulty}
    wider = TerrainConfig(difficulty={"gap": (0.1, 0.6)})
    assert wider.difficulty == {**CFG.difficulty, "gap": (0.1, 0.6)}


def test_a_registry_entry_builds_its_tile_at_its_levels_parameter() -> None:
    from sim.terrains import TerrainSpec, TileSpec, level_parameter, tile_spec

    calls = []

    def ridge(cfg: TerrainConfig, value: float, level: int, rng: np.random.Generator) -> TileSpec:
        calls.append((value, level, rng.uniform()))
        n = round(cfg.tile_size / cfg.horizontal_scale)
        surface = np.zeros((n, n))
        surface[n // 2] = value
        return TileSpec(surface=surface, box_tops=surface)

    spec = TerrainSpec("ridge", "RI", ridge, (0.05, 0.4), "1 1 1 1", train=False)
    tiles = [tile_spec(CFG, spec, lv, seed=4) for lv in LEVELS]
    assert [c[:2] for c in calls] == [(level_parameter(CFG, spec, lv), lv) for lv in LEVELS]
    assert calls[0][0] == 0.05 and calls[-1][0] == pytest.approx(0.4)  # the spec's range
    assert tiles[-1].surface.max() == pytest.approx(0.4)
    tile_spec(CFG, spec, 0, seed=4)
    assert calls[-1] == calls[0]  # the tile's generator is seeded by (seed, name, level)
    assert calls[0][2] == tile_rng(4, "ridge", 0).uniform()
    assert len({c[2] for c in calls[:NUM_LEVELS]}) == NUM_LEVELS
    renamed = TerrainSpec("ridge2", "RI", ridge, (0.05, 0.4), "1 1 1 1", train=False)
    tile_spec(CFG, renamed, 0, seed=4)
    assert calls[-1][2] != calls[0][2]  # another name, another stream


def test_width_parameters_are_realised_in_whole_cells() -> None:
    from sim.terrains import TERRAIN_SPECS, level_parameter

    gap = TERRAIN_SPECS[TID["gap"]]
    for lv in LEVELS:
        cells = level_parameter(CFG, gap, lv) / CELL
        assert cells == pytest.approx(round(cells), abs=1e-9)


def test_the_terrain_registry_must_follow_the_task_names_and_hold_real_ranges() -> None:
    import dataclasses

    from sim.terrains import TERRAIN_SPECS, _check_registry

    _check_registry(TERRAIN_SPECS)
    reversed_range = dataclasses.replace(TERRAIN_SPECS[-1], difficulty=(30.0, 0.0))
    with pytest.raises(ValueError, match=r"slope_down.*\(30.0, 0.0\)"):
        _check_registry((*TERRAIN_SPECS[:-1], reversed_range))
    with pytest.raises(ValueError, match=r"common\.tasks\.TERRAINS"):
        _check_registry(TERRAIN_SPECS[:-1])
    with pytest.raises(ValueError, match="TRAIN_TASKS"):
        _check_registry((TERRAIN_SPECS[0], dataclasses.replace(TERRAIN_SPECS[1], train=False),
                         *TERRAIN_SPECS[2:]))  # fmt: skip
