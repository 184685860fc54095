"""Head depth camera: pinhole-camera rays cast against the height grid.

Camera frame: the robot base frame (x forward, y left, z up) pitched down by ``pitch_deg``
about y, so x is the optical axis. Pixel (0, 0) is the top-left pixel as seen looking
forward: rows grow downwards, columns grow to the right (towards -y). Depth is the metric
z-depth along the optical axis of the first terrain hit, clipped to [near, far].

Each pixel ray is ``o + s * d`` with ``d`` scaled to a unit optical-axis component, so the
ray parameter ``s`` is the depth itself. A ray hits where its point first drops below the
surface of the cell under it, so stair risers and box walls are seen. As the grid is
piecewise constant, the hit is exact: the ray is traced cell by cell (Amanatides-Woo
traversal) and, in each cell, either enters below the cell's top (a wall) or crosses it
(a top face). To skip empty space, the ray first walks the blocks of ``BLOCK`` x
``BLOCK`` cells and only enters a block whose highest cell rises above the ray's lowest
point over the block. The kernel is compiled with numba and releases the GIL.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from sim.config import DepthConfig, ObsNoiseConfig
from sim.height_grid import HeightGrid

F32 = np.float32
BLOCK = 8  # cells per side of the empty-space blocks (16 cm at 2 cm cells)
BAND_ROWS = 6  # image rows per band: each band's frustum bounds its own rays' hits


class DepthCamera:
    """Renders [M, H, W] float32 depth images of the height-grid terrain for M cameras."""

    def __init__(self, cfg: DepthConfig, block: int = BLOCK) -> None:
        self.cfg = cfg
        self.block = block  # cells per side of the empty-space blocks
        self.shape = (cfg.height, cfg.width)
        self.dirs = pixel_directions(cfg)  # [P, 3] camera frame, optical-axis component 1
        self._dirs64 = self.dirs.astype(np.float64)
        self._bands = band_corners(cfg.height, cfg.width, BAND_ROWS)  # [K, 4] pixels
        p = math.radians(cfg.pitch_deg)
        c, s = math.cos(p), math.sin(p)
        self._base_to_cam = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], F32)
        self._offset = np.asarray(cfg.position, F32)

    # ------------------------------------------------------------------ pose
    def pose(self, base_pos: np.ndarray, base_rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera origin [M, 3] (m, world) and camera-to-world rotation [M, 3, 3] from the
        base position [M, 3] (m) and base-to-world rotation [M, 3, 3]."""
        pos = np.asarray(base_pos, F32).reshape(-1, 3)
        rot = np.asarray(base_rot, F32).reshape(-1, 3, 3)
        origin = pos + rot @ self._offset
        return origin.astype(F32), (rot @ self._base_to_cam).astype(F32)

    # ------------------------------------------------------------------ render
    def render(self, grid: HeightGrid, origin: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Depth images [M, H, W] float32 (m) of cameras at ``origin`` [M, 3] (m, world) with
        camera-to-world rotations ``rot`` [M, 3, 3]; a ray with no hit within far reads far."""
        origin = np.asarray(origin, np.float64).reshape(-1, 3)
        rot = np.ascontiguousarray(rot, np.float64).reshape(-1, 3, 3)
        o = origin.copy()  # x, y in cells from the grid corner, z in m
        o[:, 0] = (o[:, 0] - grid.origin[0]) / grid.cell
        o[:, 1] = (o[:, 1] - grid.origin[1]) / grid.cell
        depth = np.empty((origin.shape[0], self.dirs.shape[0]), F32)
        block_min, block_max = grid.blocks(self.block)
        _render_kernel(
            grid.heights, block_min, block_max, self.block, o, rot, self._dirs64,
            1.0 / grid.cell, self._bands, self.cfg.near, self.cfg.far, depth,
        )  # fmt: skip
        return depth.reshape(origin.shape[0], *self.shape)

    # ------------------------------------------------------------------ post-processing
    def normalize(self, depth: np.ndarray) -> np.ndarray:
        """Depth (m, any shape) mapped to [-0.5, 0.5]: (clip(d, near, far) - near) / (far -
        near) - 0.5, float32."""
        near, far = self.cfg.near, self.cfg.far
        out = np.clip(np.asarray(depth, F32), near, far)
        out -= F32(near)
        out *= F32(1.0 / (far - near))
        out -= F32(0.5)
        return out

    def add_noise(
        self, depth: np.ndarray, noise_cfg: ObsNoiseConfig, rng: np.random.Generator
    ) -> np.ndarray:
        """New float32 array: depth (m) plus Gaussian noise of std ``noise_cfg.depth`` (m),
        then a ``noise_cfg.depth_dropout`` share of pixels set to far; a plain copy when
        ``noise_cfg.enabled`` is false."""
        out = np.array(depth, dtype=F32, copy=True)
        if not noise_cfg.enabled:
            return out
        if noise_cfg.depth > 0:
            out += rng.normal(0.0, noise_cfg.depth, out.shape).astype(F32)
        if noise_cfg.depth_dropout > 0:
            out[rng.random(out.shape) < noise_cfg.depth_dropout] = self.cfg.far
        return out


# ---------------------------------------------------------------------- set-up helpers
def pixel_directions(cfg: DepthConfig) -> np.ndarray:
    """Pixel-centre ray directions [H * W, 3] (row-major pixels) in the camera frame, with
    unit optical-axis (x) component."""
    f = (cfg.width / 2) / math.tan(math.radians(cfg.hfov_deg) / 2)  # focal length, px
    cols = (np.arange(cfg.width) + 0.5 - cfg.width / 2) / f
    rows = (np.arange(cfg.height) + 0.5 - cfg.height / 2) / f
    dirs = np.empty((cfg.height, cfg.width, 3), np.float64)
    dirs[..., 0] = 1.0
    dirs[..., 1] = -cols[None, :]
    dirs[..., 2] = -rows[:, None]
    return dirs.reshape(-1, 3).astype(F32)


def band_corners(height: int, width: int, rows: int) -> np.ndarray:
    """Corner pixels [K, 4] (first, last of the top row; first, last of the bottom row) of
    the K bands of ``rows`` image rows (the last band may be shorter), row-major pixels."""
    tops = np.arange(0, height, rows)
    bottoms = np.minimum(tops + rows, height) - 1
    return np.stack(
        [tops * width, tops * width + width - 1, bottoms * width, bottoms * width + width - 1],
        axis=1,
    ).astype(np.int64)


# ---------------------------------------------------------------------- ray-casting kernel
@numba.njit(cache=True, nogil=True, inline="always")
def _ray(r: np.ndarray, dirs: np.ndarray, p: int, inv_cell: float) -> tuple[float, float, float]:
    """World direction of pixel ``p``'s ray: camera-frame ``dirs[p]`` turned by ``r`` [3, 3],
    x and y in cells (``inv_cell`` cells per m) and z in m, per m of depth."""
    x, y, z = dirs[p, 0], dirs[p, 1], dirs[p, 2]
    du = (r[0, 0] * x + r[0, 1] * y + r[0, 2] * z) * inv_cell
    dv = (r[1, 0] * x + r[1, 1] * y + r[1, 2] * z) * inv_cell
    return du, dv, r[2, 0] * x + r[2, 1] * y + r[2, 2] * z


@numba.njit(cache=True, nogil=True)
def _render_kernel(
    heights: np.ndarray,
    block_min: np.ndarray,
    block_max: np.ndarray,
    block: int,
    o: np.ndarray,
    rot: np.ndarray,
    dirs: np.ndarray,
    inv_cell: float,
    bands: np.ndarray,
    near: float,
    far: float,
    out: np.ndarray,
) -> None:
    """Fill ``out`` [M, P] with the depth (m, in [near, far]) of each pixel ray ``o[m] + s
    d``, ``d`` = ``rot[m] @ dirs[p]``: origins [M, 3] with x, y in cells and z in m,
    camera-to-world rotations [M, 3, 3], camera-frame directions [P, 3], and the corner
    pixels [K, 4] of the image's bands of rows (``band_corners``).

    The lowest and highest cells under a band's frustum (the hull of the camera origin and
    the band's corner rays at far, which holds every ray of the band) bound where its rays
    can first hit: not while above the highest, surely once below the lowest; on flat
    ground that pins every hit at once. Low bands see less ground, so their bounds are
    tighter."""
    for m in range(o.shape[0]):
        r = rot[m]
        ou, ov, oz = o[m, 0], o[m, 1], o[m, 2]
        for b in range(bands.shape[0]):
            zmin, zmax = _frustum_heights(
                block_min, block_max, block, o[m], r, dirs, inv_cell, bands[b], far
            )
            _render_band(
                heights, block_max, block, ou, ov, oz, r, dirs, inv_cell, bands[b, 0],
                bands[b, 3] + 1, zmin, zmax, near, far, out[m],
            )  # fmt: skip


@numba.njit(cache=True, nogil=True)
def _render_band(
    heights: np.ndarray,
    block_max: np.ndarray,
    block: int,
    ou: float,
    ov: float,
    oz: float,
    r: np.ndarray,
    dirs: np.ndarray,
    inv_cell: float,
    p0: int,
    p1: int,
    zmin: float,
    zmax: float,
    near: float,
    far: float,
    out: np.ndarray,
) -> None:
    """Depths ``out[p0:p1]`` (m) of one camera's pixels p0..p1-1, whose frustum lies over
    cells between ``zmin`` and ``zmax`` (m); arguments as in ``_render_kernel``."""
    for p in range(p0, p1):
        du, dv, dz = _ray(r, dirs, p, inv_cell)
        s = far
        if dz < 0.0:
            s0 = max(near, (zmax - oz) / dz)  # above every cell before this
            s_sure = (zmin - oz) / dz  # at or below every cell from here on
            if s_sure <= s0:  # pinned, as on level ground
                s = s0
            elif s0 < far:
                s1 = min(far, s_sure)
                hit = _first_hit(heights, block_max, block, ou, ov, oz, du, dv, dz, s0, s1)
                s = min(hit, s_sure)
        elif oz + dz * near < zmax:  # level or rising, but not yet above every cell
            s1 = far if dz == 0.0 else min(far, (zmax - oz) / dz)
            s = _first_hit(heights, block_max, block, ou, ov, oz, du, dv, dz, near, s1)
        out[p] = max(near, min(s, far))


@numba.njit(cache=True, nogil=True)
def _frustum_heights(
    block_min: np.ndarray,
    block_max: np.ndarray,
    block: int,
    o: np.ndarray,
    r: np.ndarray,
    dirs: np.ndarray,
    inv_cell: float,
    corners: np.ndarray,
    far: float,
) -> tuple[float, float]:
    """Lowest and highest cell (m) of the blocks under one camera's frustum up to depth
    ``far``: origin o [3], rotation r [3, 3] and directions as in ``_render_kernel``."""
    u_lo, u_hi, v_lo, v_hi = o[0], o[0], o[1], o[1]
    for c in corners:
        du, dv, _ = _ray(r, dirs, c, inv_cell)
        u, v = o[0] + far * du, o[1] + far * dv
        u_lo, u_hi, v_lo, v_hi = min(u_lo, u), max(u_hi, u), min(v_lo, v), max(v_hi, v)
    bx, by = block_max.shape
    i0, i1 = _block_range(u_lo, u_hi, block, bx)
    j0, j1 = _block_range(v_lo, v_hi, block, by)
    zmin, zmax = math.inf, -math.inf
    for i in range(i0, i1 + 1):
        for j in range(j0, j1 + 1):
            zmin = min(zmin, block_min[i, j])
            zmax = max(zmax, block_max[i, j])
    return zmin, zmax


@numba.njit(cache=True, nogil=True, inline="always")
def _block_range(lo: float, hi: float, block: int, n: int) -> tuple[int, int]:
    """First and last block index (clamped to [0, n - 1]) of the coordinates [lo, hi]."""
    a = min(max(math.floor(lo / block), 0), n - 1)
    b = min(max(math.floor(hi / block), 0), n - 1)
    return a, b


@numba.njit(cache=True, nogil=True, inline="always")
def _axis(i: int, pos: float, step: float, inv: float, size: int) -> tuple[float, float, int]:
    """For a ray coordinate at ``pos`` in cell ``i`` (cells of ``size``), moving ``step``
    per unit of s (``inv`` = 1 / step): the s-distance to the cell's next edge (>= 0), the
    s-distance between edges and the index increment (inf when the ray does not move this
    way)."""
    if step > 0.0:
        return max(((i + 1) * size - pos) * inv, 0.0), size * inv, 1
    if step < 0.0:
        return max((i * size - pos) * inv, 0.0), -size * inv, -1
    return math.inf, math.inf, 0


@numba.njit(cache=True, nogil=True)
def _first_hit(
    heights: np.ndarray,
    block_max: np.ndarray,
    block: int,
    ou: float,
    ov: float,
    oz: float,
    du: float,
    dv: float,
    dz: float,
    s0: float,
    s1: float,
) -> float:
    """Smallest s in [s0, s1] where the ray is below the surface of the cell under it
    (inf: none). Walks blocks, and the cells of blocks that may hold a hit."""
    bx, by = block_max.shape
    inv_u = 1.0 / du if du != 0.0 else 0.0
    inv_v = 1.0 / dv if dv != 0.0 else 0.0
    inv_z = 1.0 / dz if dz != 0.0 else 0.0
    s = s0
    pu, pv = ou + s * du, ov + s * dv
    bi, bj = math.floor(pu / block), math.floor(pv / block)
    ti, dti, si = _axis(bi, pu, du, inv_u, block)
    tj, dtj, sj = _axis(bj, pv, dv, inv_v, block)
    ti += s
    tj += s
    while True:
        se = min(ti, tj, s1)
        z_low = oz + dz * (se if dz < 0.0 else s)
        top = block_max[min(max(bi, 0), bx - 1), min(max(bj, 0), by - 1)]
        if z_low < top:
            hit = _first_hit_in_block(
                heights, block, bi, bj, ou, ov, oz, du, dv, dz, inv_u, inv_v, inv_z, s, se
            )
            if hit < math.inf:
                return hit
        if se >= s1:
            return math.inf
        if ti <= tj:
            bi += si
            s = ti
            ti += dti
        else:
            bj += sj
            s = tj
            tj += dtj


@numba.njit(cache=True, nogil=True)
def _first_hit_in_block(
    heights: np.ndarray,
    block: int,
    bi: int,
    bj: int,
    ou: float,
    ov: float,
    oz: float,
    du: float,
    dv: float,
    dz: float,
    inv_u: float,
    inv_v: float,
    inv_z: float,
    sa: float,
    sb: float,
) -> float:
    """Smallest s in [sa, sb] (the ray's stretch over block (bi, bj)) where the ray is
    below the cell under it (inf: none). Cells off the grid read the nearest border cell."""
    nx, ny = heights.shape
    s = sa
    pu, pv = ou + s * du, ov + s * dv
    # the stretch starts on the block's edge: keep its first cell inside the block
    i = min(max(math.floor(pu), bi * block), bi * block + block - 1)
    j = min(max(math.floor(pv), bj * block), bj * block + block - 1)
    ti, dti, si = _axis(i, pu, du, inv_u, 1)
    tj, dtj, sj = _axis(j, pv, dv, inv_v, 1)
    ti += s
    tj += s
    while True:
        se = min(ti, tj, sb)
        h = heights[min(max(i, 0), nx - 1), min(max(j, 0), ny - 1)]
        if oz + dz * s < h:  # enters the cell below its top: a wall, or already under
            return s
        if dz < 0.0 and oz + dz * se < h:  # drops through the cell's top face
            return (h - oz) * inv_z
        if se >= sb:
            return math.inf
        if ti <= tj:
            i += si
            s = ti
            ti += dti
        else:
            j += sj
            s = tj
            tj += dtj
