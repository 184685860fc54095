"""Head depth camera: pinhole geometry, terrain hits against analytic depths, noise."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from sim.config import DepthConfig, ObsNoiseConfig
from sim.depth_camera import DepthCamera
from sim.height_grid import HeightGrid

CELL = 0.02
HALF = 4.0  # m: the test grids span [-HALF, HALF) on both axes
TOL = 0.01  # m


def make_grid(heights: np.ndarray | None = None) -> HeightGrid:
    n = round(2 * HALF / CELL)
    h = np.zeros((n, n), np.float32) if heights is None else heights
    return HeightGrid(h, origin=(-HALF, -HALF), cell=CELL)


def terrain(height_of: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> HeightGrid:
    """A test grid with heights ``height_of(x, y)`` (m) at the cell centres [nx, ny]."""
    xs, ys = make_grid().cell_centres()
    x, y = np.meshgrid(xs, ys, indexing="ij")
    return make_grid(np.asarray(height_of(x, y), np.float32))


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def unit_rays(cfg: DepthConfig, base_rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit world ray directions [H, W, 3] of a pinhole camera on a base with rotation
    ``base_rot``, and its optical axis [3], built independently of the module."""
    f = (cfg.width / 2) / math.tan(math.radians(cfg.hfov_deg) / 2)
    j = np.arange(cfg.width) + 0.5 - cfg.width / 2  # to the right
    i = np.arange(cfg.height) + 0.5 - cfg.height / 2  # downwards
    cam = np.stack(np.broadcast_arrays(f, -j[None, :], -i[:, None]), axis=-1).astype(float)
    cam /= np.linalg.norm(cam, axis=-1, keepdims=True)  # camera frame: x fwd, y left, z up
    p = math.radians(cfg.pitch_deg)
    pitch = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    r = base_rot @ pitch
    return cam @ r.T, r[:, 0]


def floor_depth(cfg: DepthConfig, base_rot: np.ndarray, base_z: float) -> np.ndarray:
    """Analytic depth [H, W] of the floor z = 0 seen from a base at height ``base_z`` (m)
    with rotation ``base_rot``: a unit ray r hits at t = h_cam / -r_z, its depth is t times
    r along the optical axis (far when beyond far or never)."""
    h_cam = base_z + (base_rot @ np.array(cfg.position))[2]
    rays, axis = unit_rays(cfg, base_rot)
    down = rays[..., 2] < 0
    t = np.where(down, h_cam / np.where(down, -rays[..., 2], 1.0), np.inf)
    depth = t * (rays @ axis)
    return np.minimum(depth, cfg.far)


def render(
    cam: DepthCamera, grid: HeightGrid, base_pos: np.ndarray, base_rot: np.ndarray
) -> np.ndarray:
    origin, rot = cam.pose(np.asarray(base_pos)[None], np.asarray(base_rot)[None])
    return cam.render(grid, origin, rot)[0]


# --- pose and output ------------------------------------------------------------------------


def test_pose_offsets_and_pitches_the_camera() -> None:
    cfg = DepthConfig()
    cam = DepthCamera(cfg)
    yaw = rot_z(0.7)
    origin, rot = cam.pose(np.array([[1.0, 2.0, 0.3]]), yaw[None])
    want_origin = np.array([1.0, 2.0, 0.3]) + yaw @ np.array(cfg.position)
    np.testing.assert_allclose(origin[0], want_origin, atol=1e-6)
    _, axis = unit_rays(cfg, yaw)
    np.testing.assert_allclose(rot[0][:, 0], axis, atol=1e-6)  # optical axis 30 deg down
    assert rot[0][2, 0] == pytest.approx(-math.sin(math.radians(30.0)), abs=1e-6)
    np.testing.assert_allclose(rot[0] @ rot[0].T, np.eye(3), atol=1e-6)


def test_render_shape_dtype_and_range() -> None:
    cfg = DepthConfig()
    cam = DepthCamera(cfg)
    origin, rot = cam.pose(np.tile([0.0, 0.0, 0.3], (3, 1)), np.tile(np.eye(3), (3, 1, 1)))
    depth = cam.render(make_grid(), origin, rot)
    assert depth.shape == (3, cfg.height, cfg.width) and depth.dtype == np.float32
    assert depth.min() >= cfg.near and depth.max() <= cfg.far
    empty = cam.render(make_grid(), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    assert empty.shape == (0, cfg.height, cfg.width)


# --- flat floor -----------------------------------------------------------------------------


@pytest.mark.parametrize("base_height", [0.3, 0.45])
def test_flat_floor_matches_analytic_pinhole_depth(base_height: float) -> None:
    cfg = DepthConfig()
    cam = DepthCamera(cfg)
    depth = render(cam, make_grid(), [0.0, 0.0, base_height], np.eye(3))
    want = floor_depth(cfg, np.eye(3), base_height)
    np.testing.assert_allclose(depth, want, atol=TOL)
    assert (depth[0] == cfg.far).all()  # the top row looks above the horizon
    assert depth[-1].max() < 0.6  # the bottom row sees the floor close by


def test_centre_ray_depth_is_height_over_sin_pitch() -> None:
    cfg = DepthConfig(width=65, height=49)  # odd: the centre pixel is the principal ray
    cam = DepthCamera(cfg)
    h = 0.4
    depth = render(cam, make_grid(), [0.0, 0.0, h - cfg.position[2]], np.eye(3))
    assert depth[24, 32] == pytest.approx(h / math.sin(math.radians(30.0)), abs=TOL)


def test_flat_floor_off_grid_reads_border_cells() -> None:
    cfg = DepthConfig()
    cam = DepthCamera(cfg)
    grid = make_grid()
    for x, yaw in ((HALF - 0.3, 0.0), (-HALF - 1.0, math.pi / 4)):  # near / past the edge
        depth = render(cam, grid, [x, 0.0, 0.3], rot_z(yaw))
        np.testing.assert_allclose(depth, floor_depth(cfg, rot_z(yaw), 0.3), atol=TOL)


def test_batch_matches_single_renders() -> None:
    cam = DepthCamera(DepthConfig())
    grid = terrain(lambda x, y: np.where(x > 0.8, 0.15, 0.0))
    pos = np.array([[0.0, 0.0, 0.3], [0.3, 0.5, 0.35], [-1.0, 1.0, 0.3]])
    rots = np.stack([np.eye(3), rot_z(0.4), rot_z(-0.3) @ rot_x(0.1)])
    origin, rot = cam.pose(pos, rots)
    batch = cam.render(grid, origin, rot)
    for k in range(3):
        single = cam.render(grid, origin[k : k + 1], rot[k : k + 1])[0]
        np.testing.assert_array_equal(batch[k], single)


# --- walls and steps ------------------------------------------------------------------------


def test_wall_ahead_is_seen_at_analytic_depth() -> None:
    cfg = DepthConfig()
    cam = DepthCamera(cfg)
    x_wall, base = 1.0, np.array([0.0, 0.0, 0.3])
    depth = render(cam, terrain(lambda x, y: np.where(x >= x_wall, 1.0, 0.0)), base, np.eye(3))
    rays, axis = unit_rays(cfg, np.eye(3))
    o = base + np.array(cfg.position)
    t_floor = np.where(rays[..., 2] < 0, o[2] / np.maximum(-rays[..., 2], 1e-9), np.inf)
    t_wall = (x_wall - o[0]) / rays[..., 0]
    wall = t_wall < t_floor  # the ray reaches the wall before the floor
    assert wall.mean() > 0.3  # the upper part of the image sees the wall
    want = np.minimum(np.where(wall, t_wall, t_floor) * (rays @ axis), cfg.far)
    np.testing.assert_allclose(depth, want, atol=TOL)
    z_at_wall = o[2] + t_wall * rays[..., 2]
    assert (z_at_wall[wall] < 1.0).all()  # every wall hit is on the riser, below its top


def test_step_down_edge_is_seen_from_above() -> None:
    """A tread ending in a drop: rays that reach the tread just before its edge hit it."""
    cfg = DepthConfig()
    cam = DepthCamera(cfg)
    x_edge, drop = 0.9, 0.2
    grid = terrain(lambda x, y: np.where(x < x_edge, 0.0, -drop))
    base = np.array([0.0, 0.0, 0.3])
    depth = render(cam, grid, base, np.eye(3))
    rays, axis = unit_rays(cfg, np.eye(3))
    o = base + np.array(cfg.position)
    down = rays[..., 2] < 0
    t_top = np.where(down, o[2] / np.where(down, -rays[..., 2], 1.0), np.inf)
    on_top = o[0] + t_top * rays[..., 0] < x_edge
    t_low = np.where(down, (o[2] + drop) / np.where(down, -rays[..., 2], 1.0), np.inf)
    want = np.minimum(np.where(on_top, t_top, t_low) * (rays @ axis), cfg.far)
    np.testing.assert_allclose(depth, want, atol=TOL)


def brute_force(
    cam: DepthCamera, grid: HeightGrid, origin: np.ndarray, rot: np.ndarray
) -> np.ndarray:
    """Depth [M, H, W] from a 1 mm march along every ray (reference)."""
    cfg = cam.cfg
    dirs = np.einsum("mij,pj->mpi", rot.astype(float), cam.dirs.astype(float))
    s = np.arange(cfg.near, cfg.far, 0.001)
    pts = origin[:, None, None, :] + s[None, None, :, None] * dirs[:, :, None, :]
    under = pts[..., 2] < grid.sample(pts[..., 0], pts[..., 1])
    depth = np.where(under.any(axis=2), s[under.argmax(axis=2)], cfg.far)
    return depth.reshape(-1, cfg.height, cfg.width)


def stairs(x: np.ndarray, rise: float) -> np.ndarray:
    """Steps of ``rise`` (m) every 0.3 m from x = 0.5 m on."""
    return np.where(x < 0.5, 0.0, (np.floor((x - 0.5) / 0.3) + 1) * rise)


def boxes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    h = np.zeros_like(x)
    rng = np.random.default_rng(3)
    lo, hi = [0.6, -1.0, 0.1, 0.1, 0.05], [2.0, 1.0, 0.5, 0.5, 0.5]
    for cx, cy, w, d, top in rng.uniform(lo, hi, (12, 5)):
        h[(abs(x - cx) < w) & (abs(y - cy) < d)] = top
    return h


SCENES: dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]] = {
    "stairs_up": lambda x, y: stairs(x, 0.12),
    "stairs_down": lambda x, y: stairs(x, -0.12),
    "boxes": boxes,
}


def scene_cameras(cam: DepthCamera, grid: HeightGrid) -> tuple[np.ndarray, np.ndarray]:
    """Two cameras over a test scene: one level, one yawed and rolled."""
    pos = np.array([[0.0, 0.0, 0.3], [0.2, 0.3, 0.32]])
    pos[:, 2] += grid.sample(pos[:, 0], pos[:, 1])
    return cam.pose(pos, np.stack([np.eye(3), rot_z(0.3) @ rot_x(0.05)]))


@pytest.mark.parametrize("scene", list(SCENES))
def test_matches_brute_force_march(scene: str) -> None:
    cam = DepthCamera(DepthConfig(width=32, height=24))
    grid = terrain(SCENES[scene])
    origin, rot = scene_cameras(cam, grid)
    depth = cam.render(grid, origin, rot)
    ref = brute_force(cam, grid, origin, rot)
    # every hit is real: just past it the ray is under the surface
    dirs = np.einsum("mij,pj->mpi", rot.astype(float), cam.dirs.astype(float))
    past = origin[:, None, :] + (depth.reshape(2, -1, 1) + 1e-4) * dirs
    hit = depth.reshape(2, -1) < cam.cfg.far
    assert hit.mean() > 0.5
    assert (past[..., 2] < grid.sample(past[..., 0], past[..., 1]))[hit].all()
    # ... and first: never after the reference's first sample under the surface, and
    # within its 1 mm step of it except where the reference steps over a corner
    assert (depth <= ref + 1e-5).all()
    assert np.mean(depth < ref - 0.0011) < 0.005
    assert np.median(ref - depth) < 0.001


@pytest.mark.parametrize("scene", list(SCENES))
def test_empty_space_blocks_do_not_change_the_image(scene: str) -> None:
    grid = terrain(SCENES[scene])
    cells = DepthCamera(DepthConfig(), block=1)  # every cell is its own block
    origin, rot = scene_cameras(cells, grid)
    want = cells.render(grid, origin, rot)
    for block in (4, 8, 13):
        got = DepthCamera(DepthConfig(), block=block).render(grid, origin, rot)
        np.testing.assert_allclose(got, want, atol=1e-5)


# --- yaw and roll ---------------------------------------------------------------------------


def test_yaw_on_flat_floor_gives_the_same_image() -> None:
    cam = DepthCamera(DepthConfig())
    grid = make_grid()
    ahead = render(cam, grid, [0.0, 0.0, 0.3], np.eye(3))
    turned = render(cam, grid, [0.0, 0.0, 0.3], rot_z(math.pi / 2))
    np.testing.assert_allclose(turned, ahead, atol=1e-3)


def test_roll_tilts_the_horizon() -> None:
    cfg = DepthConfig()
    cam = DepthCamera(cfg)
    grid = make_grid()
    level = render(cam, grid, [0.0, 0.0, 0.3], np.eye(3))
    np.testing.assert_allclose(level, level[:, ::-1], atol=1e-3)  # left/right symmetric
    rolled = render(cam, grid, [0.0, 0.0, 0.3], rot_x(math.radians(15.0)))  # left side up
    np.testing.assert_allclose(rolled, floor_depth(cfg, rot_x(math.radians(15.0)), 0.3), atol=TOL)
    rows = slice(cfg.height // 2, None)
    assert (rolled[rows, 0] > rolled[rows, -1] + 0.05).all()  # the left sees farther
    assert (rolled[:, 0] == cfg.far).sum() > (rolled[:, -1] == cfg.far).sum()


# --- normalisation and noise ----------------------------------------------------------------


def test_normalize_maps_near_far_to_half_range() -> None:
    cfg = DepthConfig()
    cam = DepthCamera(cfg)
    d = np.array([cfg.near, cfg.far, 0.0, 10.0, 0.5 * (cfg.near + cfg.far)], np.float32)
    out = cam.normalize(d)
    np.testing.assert_allclose(out, [-0.5, 0.5, -0.5, 0.5, 0.0], atol=1e-6)
    assert out.dtype == np.float32


def test_noise_off_returns_an_identical_copy() -> None:
    cam = DepthCamera(DepthConfig())
    depth = np.random.default_rng(0).uniform(0.1, 1.9, (4, 48, 64)).astype(np.float32)
    off = ObsNoiseConfig(enabled=False, depth=0.1, depth_dropout=0.5)
    out = cam.add_noise(depth, off, np.random.default_rng(1))
    np.testing.assert_array_equal(out, depth)
    assert out is not depth


def test_noise_std_dropout_and_determinism() -> None:
    cfg = DepthConfig()
    cam = DepthCamera(cfg)
    depth = np.ones((20, cfg.height, cfg.width), np.float32)
    gauss = ObsNoiseConfig(enabled=True, depth=0.05, depth_dropout=0.0)
    out = cam.add_noise(depth, gauss, np.random.default_rng(0))
    assert np.std(out - depth) == pytest.approx(0.05, rel=0.03)
    assert abs(np.mean(out - depth)) < 0.002
    drop = ObsNoiseConfig(enabled=True, depth=0.0, depth_dropout=0.2)
    out = cam.add_noise(depth, drop, np.random.default_rng(0))
    assert np.mean(out == cfg.far) == pytest.approx(0.2, abs=0.01)
    assert set(np.unique(out)) == {1.0, cfg.far}
    both = ObsNoiseConfig(enabled=True, depth=0.05, depth_dropout=0.1)
    a = cam.add_noise(depth, both, np.random.default_rng(7))
    b = cam.add_noise(depth, both, np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, cam.add_noise(depth, both, np.random.default_rng(8)))
    np.testing.assert_array_equal(depth, 1.0)  # the input is left alone
