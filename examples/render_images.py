"""Render the example images shipped in ``examples/images/`` (our own synthetic doppelganger scene).

A box room whose two opposite walls carry the *same* poster: photos of one wall look like photos of
the other, so a matcher links cameras that face opposite directions — a doppelganger case by
construction. Eight cameras stand on a ring in the middle of the room and look outwards.

    python examples/render_images.py [--out examples/images] [--views 8]

Pure NumPy ray casting (one ray/box intersection per pixel); deterministic.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

ROOM = np.array([4.0, 2.0, 4.0])  # half sizes (m)
WIDTH, HEIGHT, FOCAL = 640, 480, 520.0


def value_noise(rng: np.random.Generator, size: int, octaves: int = 7) -> np.ndarray:
    """(size, size, 3) float texture in [0, 1]: sum of bilinear-upsampled random grids."""
    out = np.zeros((size, size, 3))
    for o in range(octaves):
        cells = 4 * 2**o
        grid = rng.uniform(size=(cells + 1, cells + 1, 3))
        t = np.linspace(0, cells, size, endpoint=False)
        i, f = t.astype(int), (t % 1)[:, None]
        rows = grid[i] * (1 - f[..., None]) + grid[i + 1] * f[..., None]
        out += (rows[:, i] * (1 - f.T[..., None]) + rows[:, i + 1] * f.T[..., None]) / 2**o
    out -= out.min()
    out /= out.max()
    yy, xx = np.mgrid[0:size, 0:size]
    for _ in range(40):  # sharp-edged discs give the texture corners and blobs to match on
        cy, cx, r = rng.uniform(0, size), rng.uniform(0, size), rng.uniform(0.01, 0.06) * size
        out[(yy - cy) ** 2 + (xx - cx) ** 2 < r * r] = rng.uniform(size=3)
    return out


def wall_textures(seed: int = 7, size: int = 512) -> list[np.ndarray]:
    """Textures of the walls -x, +x, -y, +y, -z, +z; the two x walls get the same poster."""
    rng = np.random.default_rng(seed)
    poster = value_noise(rng, size)
    yy, xx = np.mgrid[0:size, 0:size] / size
    poster[(np.abs(xx - 0.45) < 0.08) & (np.abs(yy - 0.5) < 0.3)] = (0.9, 0.15, 0.1)  # a red banner
    walls = [poster, poster.copy()]
    walls += [value_noise(rng, size) * 0.6 + 0.2 for _ in range(4)]
    return walls


def render(cam2world: np.ndarray, textures: list[np.ndarray]) -> np.ndarray:
    """(H, W, 3) uint8 view of the room from ``cam2world`` (OpenCV camera frame)."""
    u, v = np.meshgrid(np.arange(WIDTH), np.arange(HEIGHT))
    rays = np.stack([(u - WIDTH / 2) / FOCAL, (v - HEIGHT / 2) / FOCAL, np.ones_like(u, float)], -1)
    dirs = rays @ cam2world[:3, :3].T
    origin = cam2world[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dirs > 0, (ROOM - origin) / dirs, np.where(dirs < 0, (-ROOM - origin) / dirs, np.inf))
    axis = t.argmin(-1)
    hit = origin + t.min(-1)[..., None] * dirs
    image = np.zeros((HEIGHT, WIDTH, 3))
    for a in range(3):
        for side in (0, 1):
            mask = (axis == a) & ((hit[..., a] > 0) == bool(side))
            others = [k for k in range(3) if k != a]
            uv = (hit[mask][:, others] / (2 * ROOM[others]) + 0.5)
            if a == 0 and side == 0:  # mirror so the two x walls show the same picture from inside
                uv[:, 1] = 1 - uv[:, 1]
            tex = textures[2 * a + side]
            idx = np.clip((uv * (len(tex) - 1)).astype(int), 0, len(tex) - 1)
            image[mask] = tex[idx[:, 1], idx[:, 0]]
    return (np.clip(image, 0, 1) * 255).astype(np.uint8)


def ring_cameras(n: int, radius: float = 0.6, centre=(0.7, 0.0, 0.4)) -> list[np.ndarray]:
    """Cameras on a horizontal ring off the room centre, looking outwards (y down: the ring is in x/z).

    Off-centre, the two views of the twin walls differ in distance and perspective (they are not
    identical images), but their content is the same poster."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        forward = np.array([np.cos(a), 0.0, np.sin(a)])
        right = np.cross([0.0, 1.0, 0.0], forward)
        c2w = np.eye(4)
        c2w[:3, :3] = np.stack([right, [0.0, 1.0, 0.0], forward], 1)
        c2w[:3, 3] = np.asarray(centre) + radius * forward
        out.append(c2w)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).parent / "images"))
    parser.add_argument("--views", type=int, default=12)
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    textures = wall_textures()
    for k, c2w in enumerate(ring_cameras(args.views)):
        Image.fromarray(render(c2w, textures)).save(out / f"view_{k:02d}.jpg", quality=90)
    print(f"wrote {args.views} images to {out}")


if __name__ == "__main__":
    main()
