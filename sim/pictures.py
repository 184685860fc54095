"""PNG pictures for a person to check the terrains and the depth camera.

``python -m sim.pictures --out DIR`` writes ``terrain_map.png`` (a shaded
height image of the whole map: one row per terrain, levels 0-5 left to right) and
``depth_stairs.png`` (a student's depth image on the ascending stairs).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from common.tasks import STUDENT, TERRAINS
from sim.config import EnvConfig
from sim.height_grid import HeightGrid

# A perceptually ordered colour ramp (dark blue -> teal -> yellow), 5 anchors.
_RAMP = np.array(
    [[48, 18, 59], [40, 110, 180], [32, 170, 140], [170, 210, 60], [250, 240, 100]], np.float32
)


def colorize(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Map values [..] to RGB uint8 [.., 3] over [lo, hi]."""
    t = np.clip((values - lo) / max(hi - lo, 1e-9), 0, 1) * (len(_RAMP) - 1)
    i = np.minimum(t.astype(np.int64), len(_RAMP) - 2)
    f = (t - i)[..., None]
    return ((1 - f) * _RAMP[i] + f * _RAMP[i + 1]).astype(np.uint8)


def terrain_image(grid: HeightGrid, downsample: int = 4) -> Image.Image:
    """Shaded height image; x to the right, y up, ``downsample`` cells per pixel."""
    h = grid.heights[::downsample, ::downsample].astype(np.float32)
    cell = grid.cell * downsample
    gx, gy = np.gradient(h, cell)
    normal = np.stack([-gx, -gy, np.ones_like(h)], -1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    shade = np.clip(normal @ np.array([-0.5, 0.5, 0.7]) / np.linalg.norm([-0.5, 0.5, 0.7]), 0, 1)
    rgb = colorize(h, float(np.percentile(h, 1)), float(np.percentile(h, 99)))
    rgb = (rgb * (0.45 + 0.55 * shade[..., None])).astype(np.uint8)
    return Image.fromarray(np.ascontiguousarray(np.flipud(rgb.transpose(1, 0, 2))))


def label_rows(img: Image.Image, grid: HeightGrid, tile_size: float, downsample: int) -> None:
    """Write each terrain's name at the left of its row."""
    draw = ImageDraw.Draw(img)
    _, _, y0, _ = grid.extent
    px_per_m = 1.0 / (grid.cell * downsample)
    for row, name in enumerate(TERRAINS):
        y_world = (row + 0.5) * tile_size
        y_px = img.height - (y_world - y0) * px_per_m
        draw.text((2, y_px), name, fill=(255, 255, 255))


def depth_image(depth: np.ndarray, scale: int = 6) -> Image.Image:
    """Normalised depth [H, W] as an RGB image, near = bright, the colour ramp stretched over
    the image's own depth range so that steps and risers stand out."""
    rgb = colorize(-depth, float(-depth.max()), float(-depth.min()))
    return Image.fromarray(rgb).resize(
        (depth.shape[1] * scale, depth.shape[0] * scale), Image.NEAREST
    )


def write_pictures(out: Path, cfg: EnvConfig | None = None, seed: int = 0) -> list[Path]:
    """Build a small env, write the terrain map and a depth image on stairs; return paths."""
    from sim.env import Go1VecEnv

    cfg = cfg or EnvConfig()
    out.mkdir(parents=True, exist_ok=True)
    env = Go1VecEnv(cfg, seed=seed, num_envs=1)
    ds = 4
    img = terrain_image(env.terrain.grid, ds)
    label_rows(img, env.terrain.grid, env.terrain.tile_size, ds)
    terrain_path = out / "terrain_map.png"
    img.save(terrain_path)
    ascend = TERRAINS.index("ascend")
    env.assign(np.array([0]), np.array([ascend]), np.array([5]), np.array([STUDENT]))
    env.reset()
    # face the stairs 0.7 m before the first riser (1 m from the platform centre along +x)
    env.qpos[0, 0:2] = env.terrain.spawn_point(ascend, 5)[:2] + np.array([0.3, 0.0])
    env.qpos[0, 3:7] = (1.0, 0.0, 0.0, 0.0)
    obs = env.step(np.zeros((1, 12), np.float32)).obs
    for _ in range(cfg.observations.depth.update_interval):
        obs = env.step(np.zeros((1, 12), np.float32)).obs
    depth_path = out / "depth_stairs.png"
    depth_image(obs.depth[0]).save(depth_path)
    return [terrain_path, depth_path]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out"), help="output folder")
    args = parser.parse_args()
    for path in write_pictures(args.out):
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
