"""``sph compare CASE.toml [--reference B] [--test B] [--steps N] [--dtype float32|float64]``: two backends
against each other.

Runs two of the three backends, ``numpy`` (the reference), ``cupy`` (the CUDA kernels) and ``reference-gpu``
(the reference's code on CuPy arrays), from the same initial state in the same float type, by default the
CUDA backend against the NumPy reference, and prints which two it compared and the relative L2 and max
errors of density, pressure, acceleration, position and velocity after the first step and after N steps,
each beside its bound (sph/compare.py, docs/gpu.md). Exits 1 when an error exceeds its bound; where a
backend cannot run (no GPU, no CuPy), says so in one line (exit 2).
"""

from __future__ import annotations

import json
from pathlib import Path

from backends import get_backend

from .. import api
from ..compare import format_report
from ..config import load_case
from ..errors import SphError

BACKENDS = ("numpy", "cupy", "reference-gpu")


def add_arguments(parser) -> None:
    parser.add_argument("case", type=Path, help="the case file (TOML)")
    parser.add_argument("--reference", choices=BACKENDS, default="numpy",
                        help="the backend errors are measured against (default numpy)")
    parser.add_argument("--test", choices=BACKENDS, default="cupy", help="the backend under test (default cupy)")
    parser.add_argument("--steps", type=int, default=100, help="steps to compare after (default 100)")
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                        help="floating type of both backends (default float32)")
    parser.add_argument("--json", type=Path, default=None, help="also write the report as JSON")
    parser.add_argument("--emulate", action="store_true",
                        help="run the cupy side's GPU kernels compiled for the CPU instead of on a GPU (a "
                             "developer check of their logic where there is no GPU; needs g++)")


def _backend(name: str, args):
    if name == "cupy" and args.emulate:
        from backends.cupy.emulate import compiler, emulated_backend

        if compiler() is None:
            raise SphError("--emulate needs a C++ compiler (g++) on the PATH")
        return emulated_backend(args.dtype)
    return get_backend(name, args.dtype)  # BackendUnavailable: one line, no traceback


def main(args) -> int:
    if args.steps < 1:
        raise SphError(f"--steps must be at least 1, got {args.steps}")
    if args.reference == args.test:
        raise SphError(f"--reference and --test are both {args.test}: compare two different backends")
    if args.emulate and "cupy" not in (args.reference, args.test):
        raise SphError("--emulate stands in for the cupy backend, which neither --reference nor --test names")
    case = load_case(args.case)
    test = _backend(args.test, args)
    reference = _backend(args.reference, args)
    report = api.compare_backends(case, reference=reference, test=test, steps=args.steps)
    print(format_report(report))
    if args.json is not None:
        args.json.write_text(json.dumps(report.as_dict(), indent=2) + "\n")
    return 0 if report.passed else 1
