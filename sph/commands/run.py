"""``sph run CASE.toml``: run a case and write its VTK series, summary and (later) checkpoints."""

from __future__ import annotations

import sys
from pathlib import Path

from backends import get_backend

from ..config import load_case
from ..run import default_out_dir, run_case, summary_text


def add_arguments(parser) -> None:
    parser.add_argument("case", type=Path, help="the case file (TOML)")
    parser.add_argument("--backend", choices=("auto", "numpy", "cupy"), default="auto",
                        help="where to run (default: auto, the GPU where CuPy and a GPU work, else NumPy)")
    parser.add_argument("--dtype", choices=("float32", "float64"), default=None,
                        help="floating type (default: float32 on the GPU, float64 on NumPy)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default: runs/<case name>)")
    length = parser.add_mutually_exclusive_group()
    length.add_argument("--steps", type=int, default=None, help="number of steps (instead of the case's end time)")
    length.add_argument("--t-end", type=float, default=None, help="simulated end time in s")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def main(args) -> int:
    case = load_case(args.case)
    backend = get_backend(args.backend, args.dtype)
    out_dir = args.out if args.out is not None else default_out_dir(case)
    summary = run_case(case, backend, out_dir, steps=args.steps, t_end=args.t_end,
                       progress=not args.no_progress and sys.stderr.isatty())
    print(summary_text(summary))
    print(f"wrote {out_dir}/particles.pvd (open it in ParaView)")
    return 0
