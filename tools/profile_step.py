"""Steps of `sph bench`'s case on the GPU backend without CUDA graphs, for a profiler to see each kernel.

Builds the shipped sphere-on-terrain case scaled to COUNT particles (as `sph bench` scales it), takes a few
warm-up steps, then STEPS steps launched one kernel at a time. Under Nsight Compute, for instance:

    ncu --clock-control none -k regex:"density_pressure|forces_move" -s 12 -c 2 \
        --section SpeedOfLight --section Occupancy --section WarpStateStats \
        python tools/profile_step.py 4e6 [--option NAME=VALUE ...]

(-s skips the warm-up steps' launches; each step launches each kernel once.)
"""

from __future__ import annotations

import argparse

from sph.bench import default_case_path, initial_state, scaled_case
from sph.commands.bench import _options
from sph.config import load_case
from sph.solver import Solver


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("count", type=float, help="particles, e.g. 4e6")
    parser.add_argument("--steps", type=int, default=4)
    parser.add_argument("--warmup", type=int, default=4)
    parser.add_argument("--option", action="append", default=[], help="a CupyBackend option NAME=VALUE")
    args = parser.parse_args(argv)
    from backends.cupy import CupyBackend

    options = {**_options(args.option), "graphs": False}
    backend = CupyBackend("float32", **options)
    case = scaled_case(load_case(default_case_path()), int(args.count))
    solver = Solver(case, backend, state=initial_state(case))
    solver.advance(args.warmup)
    backend.synchronize()
    solver.advance(args.steps)
    backend.synchronize()
    print(f"{solver.state.count:,} particles, {args.warmup} + {args.steps} steps on {backend.device_name()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
