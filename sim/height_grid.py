"""Height-grid representation of the terrain: one height per square cell.

Cell ``(i, j)`` covers ``x in [x0 + i*cell, x0 + (i+1)*cell)`` and
``y in [y0 + j*cell, y0 + (j+1)*cell)``; its value is the collision surface height at
the cell centre (m). Box terrains have edges on cell boundaries, so a lookup anywhere
inside a cell returns the exact collision height. Points outside the grid read the
nearest border cell.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class HeightGrid:
    heights: np.ndarray  # [nx, ny] float32, m
    origin: tuple[float, float]  # world (x0, y0) of cell (0, 0)'s lower corner, m
    cell: float  # cell side, m

    def __post_init__(self) -> None:
        self.heights = np.ascontiguousarray(self.heights, dtype=np.float32)
        self._flat = self.heights.ravel()
        self._inv = 1.0 / self.cell
        self._nx, self._ny = self.heights.shape
        self._blocks: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) in m."""
        x0, y0 = self.origin
        return x0, x0 + self._nx * self.cell, y0, y0 + self._ny * self.cell

    def index(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Flat cell index of points (any shape), clamped to the grid."""
        ix = ((np.asarray(x) - self.origin[0]) * self._inv).astype(np.int64)
        iy = ((np.asarray(y) - self.origin[1]) * self._inv).astype(np.int64)
        np.clip(ix, 0, self._nx - 1, out=ix)
        np.clip(iy, 0, self._ny - 1, out=iy)
        return ix * self._ny + iy

    def sample(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Surface height (m) at world points ``x, y`` (same shape), float32."""
        return self._flat[self.index(x, y)]

    def blocks(self, block: int) -> tuple[np.ndarray, np.ndarray]:
        """Lowest and highest cell (m) of each ``block`` x ``block`` square of cells, each
        [ceil(nx / block), ceil(ny / block)] float32; block (I, J) holds cells
        [I*block, (I+1)*block) x [J*block, (J+1)*block). Computed once per block size."""
        if block not in self._blocks:
            bx, by = -(-self._nx // block), -(-self._ny // block)
            pad = ((0, bx * block - self._nx), (0, by * block - self._ny))
            h = np.pad(self.heights, pad, mode="edge").reshape(bx, block, by, block)
            self._blocks[block] = (
                np.ascontiguousarray(h.min(axis=(1, 3))),
                np.ascontiguousarray(h.max(axis=(1, 3))),
            )
        return self._blocks[block]

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """World x [nx] and y [ny] of cell centres, m."""
        x0, y0 = self.origin
        xs = x0 + (np.arange(self._nx) + 0.5) * self.cell
        ys = y0 + (np.arange(self._ny) + 0.5) * self.cell
        return xs, ys
