"""The pictures a person checks the terrains and the camera with."""

from pathlib import Path

import numpy as np
from PIL import Image

from common.tasks import NUM_LEVELS, TERRAINS
from sim.pictures import write_pictures


def test_writes_terrain_map_and_stairs_depth(tmp_path: Path) -> None:
    terrain_png, depth_png = write_pictures(tmp_path)
    terrain = np.asarray(Image.open(terrain_png))
    # a row of 8 m tiles per terrain x 6 levels plus a 3 m border, 2 cm cells, 4 cells a pixel
    rows, levels = len(TERRAINS), NUM_LEVELS
    assert terrain.shape == ((rows * 8 + 6) * 50 // 4, (levels * 8 + 6) * 50 // 4, 3)
    assert terrain.std() > 10
    depth = np.asarray(Image.open(depth_png))
    assert depth.shape == (48 * 6, 64 * 6, 3)
    rows = depth[:, depth.shape[1] // 2].astype(float).mean(axis=1)
    # floor, riser, tread: the depth along the centre column is not monotonic
    assert np.ptp(rows) > 100 and (np.diff(rows[::6]) > 0).any() and (np.diff(rows[::6]) < 0).any()
