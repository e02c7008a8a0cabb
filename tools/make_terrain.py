"""Generate the landscape of cases/sphere_on_terrain.toml: a 16-bit height map and its RGB normal map.

The surface is an analytic function of (x, y) in metres over EXTENT (a meandering valley between two hills,
tilted gently so the valley drains towards x = 0), sampled at the pixel centres of a SIZE x SIZE map:

    h(x, y) = 0.015 + 0.05 (1 - exp(-d^2 / (2 w^2))) + 0.035 G(x, y; 0.25, 0.78, 0.09)
              + 0.03 G(x, y; 0.72, 0.16, 0.10) + 0.015 x / L,
    d = y - (0.45 + 0.08 sin(2 pi x / L)),  w = 0.13 m,  G(x, y; cx, cy, r) = exp(-((x-cx)^2 + (y-cy)^2) / (2 r^2))

The height map stores (h - lo) / (hi - lo) in 16 bits (HEIGHT_RANGE = (lo, hi)). The normal map stores the
*analytic* unit normal (-dh/dx, -dh/dy, 1)/|.| (derivatives by central differences of the function with a
1 um step, not of the pixels), 8 bits per channel, code = round(255 (n + 1) / 2), green = +y (OpenGL).
So loading the pair checks the pixels against an independent computation of the same surface.

Both pictures are maps seen from above: x to the right, y up the picture, so the file's first row is the
largest y (sph/terrain.py reads them the same way). The output is deterministic: running the script again
writes identical pixels.

Run:  python tools/make_terrain.py            (writes cases/terrain/hills_height.png and hills_normal.png)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

SIZE = 256                      # pixels along each axis
EXTENT = (1.0, 1.0)             # m, first to last pixel centre along x and y
ORIGIN = (0.0, 0.0)             # m, world position of the bottom-left pixel centre
HEIGHT_RANGE = (0.0, 0.125)     # m, heights of pixel codes 0 and 65535
HEIGHT_FILE = "hills_height.png"
NORMAL_FILE = "hills_normal.png"
REPO = Path(__file__).resolve().parent.parent


def height(x, y):
    """Surface height in m at world (x, y) in m (arrays broadcast)."""
    length = EXTENT[0]

    def bump(cx, cy, radius):
        return np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2.0 * radius**2))

    d = y - (0.45 + 0.08 * np.sin(2.0 * np.pi * x / length))
    valley = 0.05 * (1.0 - np.exp(-d**2 / (2.0 * 0.13**2)))
    return 0.015 + valley + 0.035 * bump(0.25, 0.78, 0.09) + 0.03 * bump(0.72, 0.16, 0.10) + 0.015 * x / length


def analytic_normals(x, y, step: float = 1e-6):
    """Unit normals (..., 3) of the surface ``height`` at (x, y), from central differences of the function."""
    dh_dx = (height(x + step, y) - height(x - step, y)) / (2.0 * step)
    dh_dy = (height(x, y + step) - height(x, y - step)) / (2.0 * step)
    n = np.stack([-dh_dx, -dh_dy, np.ones_like(dh_dx)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def pixel_centres():
    """World x (ny, nx) and y (ny, nx) of the pixel centres, row 0 at y = ORIGIN[1] (bottom of the picture)."""
    xs = ORIGIN[0] + EXTENT[0] * np.arange(SIZE) / (SIZE - 1)
    ys = ORIGIN[1] + EXTENT[1] * np.arange(SIZE) / (SIZE - 1)
    return np.meshgrid(xs, ys, indexing="xy")


def make_maps() -> tuple[np.ndarray, np.ndarray]:
    """(height codes (SIZE, SIZE) uint16, normal codes (SIZE, SIZE, 3) uint8), picture rows top-down."""
    x, y = pixel_centres()
    h = height(x, y)
    lo, hi = HEIGHT_RANGE
    if h.min() < lo or h.max() > hi:
        raise SystemExit(f"heights {h.min():.4f}..{h.max():.4f} m fall outside HEIGHT_RANGE {HEIGHT_RANGE}")
    height_codes = np.round((h - lo) / (hi - lo) * 65535.0).astype(np.uint16)
    normal_codes = np.clip(np.round((analytic_normals(x, y) + 1.0) * 127.5), 0, 255).astype(np.uint8)
    return height_codes[::-1].copy(), normal_codes[::-1].copy()  # top row of the picture = largest y


def write_maps(directory: Path) -> tuple[Path, Path]:
    from PIL import Image

    directory.mkdir(parents=True, exist_ok=True)
    height_codes, normal_codes = make_maps()
    height_path, normal_path = directory / HEIGHT_FILE, directory / NORMAL_FILE
    Image.fromarray(height_codes).save(height_path, optimize=True)  # uint16 -> mode I;16, a 16-bit PNG
    Image.fromarray(normal_codes, mode="RGB").save(normal_path, optimize=True)
    return height_path, normal_path


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=REPO / "cases" / "terrain", help="output folder")
    args = parser.parse_args(argv)
    for path in write_maps(args.out):
        print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB)")
    x, y = pixel_centres()
    h = height(x, y)
    print(f"heights {h.min():.4f}..{h.max():.4f} m; steepest slope "
          f"{np.degrees(np.arccos(analytic_normals(x, y)[..., 2].min())):.1f} deg")


if __name__ == "__main__":
    main()
