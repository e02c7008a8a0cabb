"""``sph render RUN_DIR``: a picture of a run folder (PNG), or of its whole series (GIF, MP4)."""

from __future__ import annotations

import math

from pathlib import Path

from ..errors import SphError
from ..render import COLOR_FIELDS, View, render_run


def _size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(part) for part in text.lower().split("x"))
    except ValueError:
        raise SphError(f"--size wants WIDTHxHEIGHT in pixels, e.g. 1200x800, got '{text}'") from None
    if not (16 <= width <= 8192 and 16 <= height <= 8192):
        raise SphError(f"--size {text}: each side must be 16..8192 pixels")
    return width, height


def add_arguments(parser) -> None:
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a folder written by `sph run`")
    parser.add_argument("--out", type=Path, default=None,
                        help="FILE.png (one frame), FILE.gif or FILE.mp4 (the series; MP4 needs imageio-ffmpeg); "
                             "default RUN_DIR/render.png")
    which = parser.add_mutually_exclusive_group()
    which.add_argument("--frame", type=int, default=None,
                       help="frame number for a PNG (0 is the first, -1 the last; default: the last)")
    which.add_argument("--time", type=float, default=None, help="for a PNG, the frame nearest this simulated time in s")
    parser.add_argument("--color", choices=tuple(COLOR_FIELDS), default="speed", help="colour the particles by (default: speed)")
    parser.add_argument("--clim", type=float, nargs=2, metavar=("LOW", "HIGH"), default=None,
                        help="colour range (default: that of the frames drawn; speed from 0)")
    parser.add_argument("--size", type=str, default="1200x800", help="picture size WIDTHxHEIGHT in pixels (default 1200x800)")
    parser.add_argument("--azimuth", type=float, default=View.azimuth,
                        help=f"camera angle around the up axis in degrees (default {View.azimuth:g})")
    parser.add_argument("--elevation", type=float, default=View.elevation,
                        help=f"camera angle above the horizontal in degrees (default {View.elevation:g})")
    parser.add_argument("--zoom", type=float, default=View.zoom, help=f"camera zoom (default {View.zoom:g})")
    parser.add_argument("--every", type=int, default=1, help="GIF/MP4: draw every N-th frame (default 1)")
    parser.add_argument("--fps", type=float, default=25.0, help="GIF/MP4: frames per second (default 25)")


def main(args) -> int:
    if args.fps <= 0:
        raise SphError(f"--fps must be positive, got {args.fps}")
    if not (args.zoom > 0 and math.isfinite(args.zoom)):
        raise SphError(f"--zoom must be a positive number, got {args.zoom}")
    if not (math.isfinite(args.azimuth) and math.isfinite(args.elevation)):
        raise SphError(f"--azimuth and --elevation must be finite angles in degrees, got {args.azimuth} "
                       f"and {args.elevation}")
    if args.clim is not None and not args.clim[1] > args.clim[0]:
        raise SphError(f"--clim wants LOW < HIGH, got {args.clim[0]} {args.clim[1]}")
    view = View(size=_size(args.size), color=args.color, clim=tuple(args.clim) if args.clim else None,
                azimuth=args.azimuth, elevation=args.elevation, zoom=args.zoom)
    out = render_run(args.run_dir, args.out, frame=args.frame, time=args.time, view=view, every=args.every,
                     fps=args.fps)
    print(f"wrote {out}")
    return 0
