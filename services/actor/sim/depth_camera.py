"""Head depth camera: batched ray casting of pinhole-camera rays against the height grid.

Camera frame: the robot base frame (x forward, y left, z up) pitched down by ``pitch_deg``
about y, so x is the optical axis. Pixel (0, 0) is the top-left pixel as seen looking
forward: rows grow downwards, columns grow to the right (towards -y). Depth is the metric
z-depth along the optical axis of the first terrain hit, clipped to [near, far].

Each pixel ray is ``o + s * d`` with ``d`` scaled to a unit optical-axis component, so the
ray parameter ``s`` is the depth itself. A ray hits where its point drops below the grid
surface, so stair risers and box walls are seen. The lowest and highest cells under a
camera's frustum bound each ray's first hit to a depth range ``[s_lo, s_hi]`` (above the
highest cell a ray cannot be under the surface, below the lowest it surely is); a ray
pinned to a range narrower than the refinement accuracy needs no march (flat ground).
The other rays are marched over their range in equal steps of at most ``march_step``, a
few steps per round for all rays at once (rays drop out once they have a bracket), and a
bracket that holds a hit is refined by ``refine_iterations`` bisections; as the grid is
piecewise constant, a hit on a cell's top face is then solved exactly.

Besides a step under the surface, the march stops where the ray at step k is under the
cell height of step k - 1 after the surface fell (it may have dropped through that cell's
top just before its edge) or where it was under the cell height of step k at step k - 1
(a rising ray may have clipped a wall's top edge). Such brackets are settled exactly and
the ray marches on when they hold no hit. Terrain features thinner than a step that
neither of its end samples touches can still be missed.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from common.config import DepthConfig, ObsNoiseConfig
from services.actor.sim.height_grid import HeightGrid

F32 = np.float32
CHUNKS = (4, 8)  # march steps per ray in each round (the last repeats); hit rays drop out
BLOCK = 16384  # rays traced together, so that the working arrays stay in cache
COMPACT = 0.75  # drop finished rays once fewer than this share of the working table is live
SETTLE_ROUNDS = 2  # per chunk: brackets that turned out empty are followed this often
DROP_MIN = 0.015  # m: a fall of the surface between steps beyond this is checked for a corner hit
_EPS_Z = 1e-4  # m below the lowest cell at which a ray is surely under the surface


class DepthCamera:
    """Renders [M, H, W] float32 depth images of the height-grid terrain for M cameras."""

    def __init__(self, cfg: DepthConfig) -> None:
        self.cfg = cfg
        self.shape = (cfg.height, cfg.width)
        self.dirs = pixel_directions(cfg)  # [P, 3] camera frame, optical-axis component 1
        corners = [0, cfg.width - 1, (cfg.height - 1) * cfg.width, cfg.height * cfg.width - 1]
        self._corners_t = np.ascontiguousarray(self.dirs[corners].T)  # [3, 4]
        self._dirs_t = np.ascontiguousarray(self.dirs.T)  # [3, P]
        p = math.radians(cfg.pitch_deg)
        c, s = math.cos(p), math.sin(p)
        self._base_to_cam = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], F32)
        self._offset = np.asarray(cfg.position, F32)
        # a ray whose hit is pinned to a depth range this narrow needs no march (m)
        self._tolerance = cfg.march_step / 2.0**cfg.refine_iterations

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
        origin = np.asarray(origin, F32).reshape(-1, 3)
        rot = np.asarray(rot, F32).reshape(-1, 3, 3)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            depth = self._render(grid, origin, rot)
        return depth.reshape(origin.shape[0], *self.shape)

    def _render(self, grid: HeightGrid, origin: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Flat depth [M * P] (m) of every pixel ray."""
        cfg = self.cfg
        o = _to_grid_units(grid, origin)
        inv_cell = F32(1.0 / grid.cell)
        d = rot @ self._dirs_t  # [M, 3, P], world, m per m of depth
        lo, hi = self._footprint(o, rot, cfg.far, inv_cell)
        zmin, zmax, inside = _height_bounds(grid, lo, hi)
        s_lo, s_hi, sure, dead = _ray_bounds(o[:, 2:3], d[:, 2], zmin, zmax, cfg.near, cfg.far)
        # a ray pinned to a range narrower than the refinement accuracy that surely hits in
        # it, or ends at far, reads its start
        pinned = (s_hi - s_lo <= self._tolerance) & (sure | (s_hi >= F32(cfg.far)))
        depth = np.where(pinned & ~dead, s_lo, F32(cfg.far)).ravel()
        todo = np.flatnonzero(~(pinned | dead).ravel())
        if todo.size:
            tab = _ray_table(o, d, inv_cell, s_lo, s_hi, cfg.march_step)
            if todo.size < depth.size:
                tab = tab.take(todo, axis=1)
            tracer = _Tracer(grid, not inside, cfg.refine_iterations)
            depth[todo] = tracer.trace(tab)
        np.clip(depth, cfg.near, cfg.far, out=depth)
        return depth

    def _footprint(
        self, o: np.ndarray, rot: np.ndarray, s_max: float, inv_cell: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """Grid-unit (u, v) box corners lo, hi [M, 2] holding every ray point of depth
        <= s_max (the frustum is the hull of the origin and its corner rays)."""
        ends = (rot[:, :2] @ self._corners_t) * F32(s_max * inv_cell)  # [M, 2, 4]
        ends += o[:, :2, None]
        lo = np.minimum(ends.min(axis=2), o[:, :2])
        hi = np.maximum(ends.max(axis=2), o[:, :2])
        return lo, hi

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


def _to_grid_units(grid: HeightGrid, origin: np.ndarray) -> np.ndarray:
    """Camera origins [M, 3] with x, y in cells from the grid corner (z stays in m)."""
    o = origin.copy()
    o[:, 0] = (o[:, 0] - F32(grid.origin[0])) * F32(1.0 / grid.cell)
    o[:, 1] = (o[:, 1] - F32(grid.origin[1])) * F32(1.0 / grid.cell)
    return o


def _height_bounds(
    grid: HeightGrid, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray, bool]:
    """Lowest and highest cell [M] (m) under each grid-unit box [M, 2] x 2, and whether
    every box lies inside the grid."""
    nx, ny = grid.shape
    inside = bool((lo >= 0).all() and (hi[:, 0] < nx).all() and (hi[:, 1] < ny).all())
    top = np.array([nx - 1, ny - 1])
    i0 = np.clip(np.floor(lo).astype(np.int64), 0, top)
    i1 = np.clip(np.floor(hi).astype(np.int64), 0, top) + 1
    m = lo.shape[0]
    zmin, zmax = np.empty(m, F32), np.empty(m, F32)
    for c in range(m):
        win = grid.heights[i0[c, 0] : i1[c, 0], i0[c, 1] : i1[c, 1]]
        zmin[c], zmax[c] = win.min(), win.max()
    return zmin, zmax, inside


def _ray_bounds(
    oz: np.ndarray, dz: np.ndarray, zmin: np.ndarray, zmax: np.ndarray, near: float, far: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Depth range s_lo, s_hi [M, P] (m) holding each ray's first hit, whether a hit in it
    is sure [M, P] and whether the ray cannot hit at all [M, P].

    ``oz`` [M, 1] is the camera height (m), ``dz`` [M, P] the ray's rise per m of depth and
    ``zmin``, ``zmax`` [M] the height bounds under the frustum (m). A ray cannot be under
    the surface while above ``zmax`` and surely is once below ``zmin``.
    """
    inv = F32(1.0) / dz
    s_top = (zmax[:, None] - oz) * inv  # the ray crosses the highest cell
    s_bot = (zmin[:, None] - F32(_EPS_Z) - oz) * inv  # ... and is under the lowest
    down = dz < 0
    s_lo = np.where(down, np.fmax(s_top, F32(near)), F32(near))
    s_hi = np.where(down, np.fmax(np.fmin(s_bot, F32(far)), s_lo), np.fmin(s_top, F32(far)))
    dead = (s_hi < s_lo) | (s_lo > F32(far))
    sure = down & (s_bot <= F32(far)) & ~dead
    return s_lo, s_hi, sure, dead


def _ray_table(
    o: np.ndarray,
    d: np.ndarray,
    inv_cell: np.float32,
    s_lo: np.ndarray,
    s_hi: np.ndarray,
    step: float,
) -> np.ndarray:
    """March table [9, R] (R = M * P rays) with rows u0, v0, z0, du, dv, dz, n, s0, ds.

    Step k of a ray sits at depth s0 + k ds and grid point (u0 + k du, v0 + k dv,
    z0 + k dz) (u, v in cells, z in m); n equal steps of at most ``step`` lead from
    s0 = s_lo to s_hi.
    """
    m, _, p = d.shape
    span = s_hi - s_lo
    n = np.maximum(np.ceil(span / F32(step)), F32(1.0))
    ds = span / n
    scale = np.array([inv_cell, inv_cell, 1.0], F32)[:, None, None]
    dd = d.transpose(1, 0, 2) * scale  # [3, M, P]
    tab = np.empty((9, m, p), F32)
    np.multiply(dd, s_lo, out=tab[0:3])
    tab[0:3] += o.T[:, :, None]
    np.multiply(dd, ds, out=tab[3:6])
    tab[6], tab[7], tab[8] = n, s_lo, ds
    return tab.reshape(9, m * p)


class _Tracer:
    """Marches and refines the rays of a march table against one height grid."""

    def __init__(self, grid: HeightGrid, clamp: bool, iterations: int) -> None:
        if grid.heights.size >= 2**31:
            raise ValueError("height grid too large for 32-bit cell indices")
        self.flat = grid.heights.ravel()
        self.nx, self.ny = grid.shape
        self.clamp = clamp  # some ray points may lie off the grid: clamp to the border
        self.iterations = iterations

    def trace(self, tab: np.ndarray) -> np.ndarray:
        """Depth [R] (m, not clipped) of the first hit of each ray of a march table; rays
        that reach s_hi without a hit read far beyond any clip range."""
        r = tab.shape[1]
        depth = np.empty(r, F32)
        edges = np.linspace(0, r, -(-r // BLOCK) + 1).astype(int)
        for b0, b1 in itertools.pairwise(edges):
            depth[b0:b1] = self._trace_block(tab[:, b0:b1])
        return depth

    def _trace_block(self, tab: np.ndarray) -> np.ndarray:
        """Depth [R] (m) of the rays of one block (inf: no hit)."""
        ev = self.march(tab)
        t = ev.t_hit
        todo = np.flatnonzero(ev.k * np.isnan(t))
        if todo.size == tab.shape[1]:
            t = self.refine(tab, ev.k - F32(1.0), ev.t_end)
        elif todo.size:
            sub = tab[:6].take(todo, axis=1)
            t[todo] = self.refine(sub, ev.k[todo] - F32(1.0), ev.t_end[todo])
        depth = tab[7] + t * tab[8]
        depth[ev.k == 0] = np.inf
        return depth

    def points(self, tab: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Grid point (u, v, z) [3, *S] at step t of each ray and the flat index (int32)
        [*S] of its cell; t [R] gives S = [R], t [K, 1] or [K, R] gives S = [K, R]."""
        ex = (slice(None),) + (None,) * (t.ndim - 1)
        p = t[None] * tab[3:6][ex]
        p += tab[0:3][ex]
        if self.clamp:
            np.clip(p[0], 0, self.nx - 1, out=p[0])
            np.clip(p[1], 0, self.ny - 1, out=p[1])
        iuv = p[0:2].astype(np.int32)
        iuv[0] *= self.ny
        iuv[0] += iuv[1]
        return p, iuv[0]

    def height(self, tab: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Surface height (m) under step t of each ray, shaped as in ``points``."""
        return self.flat.take(self.points(tab, t)[1], mode="clip")

    def below(self, tab: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Whether step t of each ray is under the surface, shaped as in ``points``."""
        p, cell = self.points(tab, t)
        return p[2] < self.flat.take(cell, mode="clip")

    def march(self, tab: np.ndarray) -> _Events:
        """Coarse march: each ray's first bracket of steps (k - 1, k] that holds a hit, and
        whatever of the hit is known already (see ``_Events``).

        Rays are marched a chunk of steps per round, and finished rays leave the working
        table once they make up a good share of it.
        """
        out = _Events(tab.shape[1])
        act, cur = np.arange(tab.shape[1]), tab[:7]
        alive = np.ones(tab.shape[1], bool)
        k0, rnd = 1, 0
        while True:
            size = CHUNKS[min(rnd, len(CHUNKS) - 1)]
            steps = np.minimum(np.arange(k0 - 1, k0 + size, dtype=F32)[:, None], cur[6])
            p, cell = self.points(cur, steps)  # steps past s_hi repeat its sample
            h = self.flat.take(cell, mode="clip")  # [size + 1, Ra]: steps k0 - 1 ...
            if rnd == 0:  # a ray already under the surface at s_lo hits there
                start = np.flatnonzero(p[2, 0] < h[0])
                out.exact(act[start], F32(1.0), F32(0.0))
                alive[start] = False
            self._brackets(out, cur, act, alive, p[2], h, k0)
            k0, rnd = k0 + size, rnd + 1
            alive &= cur[6] >= k0
            keep = np.flatnonzero(alive)
            if not keep.size:
                return out
            if keep.size < COMPACT * alive.size:
                act, cur, alive = act[keep], cur.take(keep, axis=1), alive[keep]

    def _brackets(
        self,
        out: _Events,
        cur: np.ndarray,
        act: np.ndarray,
        alive: np.ndarray,
        z: np.ndarray,
        h: np.ndarray,
        k0: int,
    ) -> None:
        """Record the first bracket (k - 1, k] with a hit of each live ray in one chunk of
        samples: ray heights z and cell heights h [K + 1, Ra] (m) at steps k0 - 1 ...;
        rays that get one are marked finished in ``alive``.

        A bracket may hold a hit when step k is under the surface; when the ray at step k is
        under the cell height of step k - 1 and the surface fell by more than ``DROP_MIN``
        (the ray may have dropped through that cell's top just before its edge); or when
        the ray at step k - 1 was under the cell height of step k (a rising ray may have
        clipped that cell's wall). The latter two are settled at once; when they hold no
        hit, the next such bracket of the chunk is taken; after ``SETTLE_ROUNDS`` of these,
        only steps under the surface count for the rest of the chunk.
        """
        zn, zp, hn, hp = z[1:], z[:-1], h[1:], h[:-1]
        # the lower end of each step: the ray at step k falling, at step k - 1 rising
        maybe = np.minimum(zn, zp) < np.where(hp > hn + F32(DROP_MIN), hp, hn)
        anyb, first = _first_true(maybe)
        cols = np.flatnonzero(anyb & alive)
        rows = first[cols].astype(np.intp)
        n = zn.shape[1]
        for attempt in range(SETTLE_ROUNDS + 1):
            if not cols.size:
                return
            i = rows * n + cols
            hk = np.stack([hp.reshape(-1)[i], hn.reshape(-1)[i]])  # cell heights at k - 1, k
            zk = zn.reshape(-1)[i]
            k = rows + F32(k0)
            under = zk < hk[1]
            out.bracket(act[cols[under]], k[under], k[under])
            alive[cols] = False
            if under.all():
                return
            rest = ~under
            cols, rows, k, zk, hk = cols[rest], rows[rest], k[rest], zk[rest], hk[:, rest]
            drop = zk < hk[0]
            t, ok = self._over_cell(cur.take(cols, axis=1), np.where(drop, hk[0], hk[1]), k)
            out.exact(act[cols[ok & drop]], k[ok & drop], t[ok & drop])
            out.bracket(act[cols[ok & ~drop]], k[ok & ~drop], t[ok & ~drop])
            if ok.all():
                return
            cols, rows = cols[~ok], rows[~ok]
            alive[cols] = True  # march on from the next possible bracket of this chunk
            if attempt + 1 < SETTLE_ROUNDS:
                later = maybe.take(cols, axis=1)
            else:  # enough settling: only steps under the surface count from here
                later = zn.take(cols, axis=1) < hn.take(cols, axis=1)
            later &= np.arange(later.shape[0])[:, None] > rows
            anyb, first = _first_true(later)
            cols, rows = cols[anyb], first[anyb].astype(np.intp)

    def _over_cell(
        self, tab: np.ndarray, h: np.ndarray, k: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Step [R] where each ray passes height h [R] (m) between steps k - 1 and k, and
        whether it is over a cell of that height there."""
        t = (h - tab[2]) / tab[5]
        ok = (t >= k - F32(1.0)) & (t <= k)
        ok &= self.height(tab, t) == h
        return t, ok

    def refine(self, tab: np.ndarray, ta: np.ndarray, tb: np.ndarray) -> np.ndarray:
        """First hit step t [R] (fractional) in the brackets [ta, tb] (ta above the surface,
        just before tb under it) of the rays ``tab``: ``iterations`` bisections; then the
        hit on the top face of the cell at the final bracket's end where a falling ray drops
        through it within the bracket (exact), else the final bracket's midpoint."""
        w = tb - ta
        for _ in range(self.iterations):
            w *= F32(0.5)
            tm = ta + w
            ta = np.where(self.below(tab, tm), ta, tm)
        tb = ta + w
        h = self.height(tab, tb)
        t = (h - tab[2]) / tab[5]
        ok = (t >= ta) & (t <= tb) & (tab[5] < 0)
        ok &= self.height(tab, t) == h
        return np.where(ok, t, ta + F32(0.5) * w)


class _Events:
    """Per-ray march results: the bracket step k [R] (float32, 0: no hit), the exact hit
    step t_hit [R] (NaN: still to refine) and the end t_end [R] of the bracket [k - 1,
    t_end] to refine."""

    def __init__(self, r: int) -> None:
        self.k = np.zeros(r, F32)
        self.t_hit = np.full(r, np.nan, F32)
        self.t_end = np.zeros(r, F32)

    def bracket(self, ids: np.ndarray, k: np.ndarray, t_end: np.ndarray) -> None:
        """Rays ``ids`` hit in [k - 1, t_end]."""
        self.k[ids], self.t_end[ids] = k, t_end

    def exact(self, ids: np.ndarray, k: np.ndarray, t: np.ndarray) -> None:
        """Rays ``ids`` hit at step t, found in bracket (k - 1, k]."""
        self.k[ids], self.t_hit[ids] = k, t


def _first_true(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For a bool [K, R] mask: whether each column has a true [R] and the row of its first
    true [R] (int)."""
    if mask.shape[0] > 8 or mask.shape[1] < 512:
        return mask.any(axis=0), mask.argmax(axis=0)
    seen = mask[0].copy()
    first = (~seen).view(np.uint8)
    for row in mask[1:]:
        seen |= row
        first += (~seen).view(np.uint8)
    return seen, first
