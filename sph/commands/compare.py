"""``sph compare CASE.toml [--steps N] [--dtype float32|float64]``: the GPU backend against the reference.

Runs the NumPy reference and the CuPy backend from the same initial state in the same float type and prints
the relative L2 and max errors of density, pressure, acceleration, position and velocity after the first
step and after N steps, each beside its bound (sph/compare.py, docs/gpu.md). Exits 1 when an error exceeds
its bound; where no GPU works, says so in one line (exit 2).
"""

from __future__ import annotations

import json
from pathlib import Path

from backends import get_backend

from ..compare import compare_case, format_report
from ..config import load_case
from ..errors import SphError


def add_arguments(parser) -> None:
    parser.add_argument("case", type=Path, help="the case file (TOML)")
    parser.add_argument("--steps", type=int, default=100, help="steps to compare after (default 100)")
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                        help="floating type of both backends (default float32)")
    parser.add_argument("--json", type=Path, default=None, help="also write the report as JSON")
    parser.add_argument("--emulate", action="store_true",
                        help="test the GPU kernels compiled for the CPU instead of on a GPU (a developer "
                             "check of their logic where there is no GPU; needs g++)")


def main(args) -> int:
    if args.steps < 1:
        raise SphError(f"--steps must be at least 1, got {args.steps}")
    case = load_case(args.case)
    if args.emulate:
        from backends.cupy.emulate import compiler, emulated_backend

        if compiler() is None:
            raise SphError("--emulate needs a C++ compiler (g++) on the PATH")
        test = emulated_backend(args.dtype)
    else:
        test = get_backend("cupy", args.dtype)  # BackendUnavailable: one line, no traceback
    reference = get_backend("numpy", args.dtype)
    report = compare_case(case, test, reference, steps=args.steps)
    print(format_report(report))
    if args.json is not None:
        args.json.write_text(json.dumps(report.as_dict(), indent=2) + "\n")
    return 0 if report.passed else 1
