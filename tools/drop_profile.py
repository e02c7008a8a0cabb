"""How fast the bench's drop moves, step by step: the fastest particle's step in support radii.

Steps the bench's case (cases/sphere_on_terrain.toml scaled to COUNT particles, as `sph bench` scales it) on
a backend and prints, every EVERY steps up to END, |v|_max dt / R (``sph.solver.max_step_over_radius``): the
margin a walk over a kept cell table needs, which the GPU backend compares with ``keep_table_below`` to
choose whether to keep its table at each resume point (Backend.start_interval), and the time since the drop. Use it to
pick ``sph bench --start-step`` values for the free fall, the landing and the splash.

    python tools/drop_profile.py [COUNT] [--end STEPS] [--every STEPS] [--backend numpy|cupy]
                                                                 (default 1e5, 800, 50, numpy)
"""

from __future__ import annotations

import argparse
import time

from backends import get_backend
from sph.bench import default_case_path, initial_state, scaled_case
from sph.config import load_case
from sph.solver import Solver, max_step_over_radius


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("count", nargs="?", type=float, default=1e5, help="particles (default 1e5)")
    parser.add_argument("--end", type=int, default=800, help="last step to print (default 800)")
    parser.add_argument("--every", type=int, default=50, help="steps between lines (default 50)")
    parser.add_argument("--backend", default="numpy", help="numpy (default) or cupy")
    parser.add_argument("--dtype", default="float32")
    args = parser.parse_args(argv)
    case = scaled_case(load_case(default_case_path()), int(args.count))
    solver = Solver(case, get_backend(args.backend, args.dtype), state=initial_state(case))
    print(f"{solver.state.count:,} particles, dt {solver.params.dt:g} s, R {solver.params.support_radius:g} m")
    print(f"{'step':>6} {'t (s)':>8} {'|v|dt/R':>8} {'wall (s)':>9}")
    start = time.perf_counter()
    while True:
        print(f"{solver.state.step:>6} {solver.state.time:>8.4f} "
              f"{max_step_over_radius(solver.state, solver.params):>8.4f} {time.perf_counter() - start:>9.1f}",
              flush=True)
        if solver.state.step + args.every > args.end:
            break
        solver.advance(args.every)


if __name__ == "__main__":
    main()
