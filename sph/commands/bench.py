"""``sph bench [--backend cupy|numpy] [--particles 1e4,1e5,...] [--json FILE] [--plot FILE.png]``.

Iterations per second against particle count on the shipped sphere-on-terrain case scaled to each count at
the same spacing and support radius (sph/bench.py says how it is measured; docs/performance.md has the
figures).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from backends import NAMES, get_backend

from ..bench import DEFAULT_COUNTS, format_table, parse_counts, plot, run_bench
from ..errors import SphError
from .run import parse_overrides


def add_arguments(parser) -> None:
    parser.add_argument("--backend", choices=NAMES, default="auto",
                        help="backend to measure (default: auto, the GPU where one works)")
    parser.add_argument("--dtype", choices=("float32", "float64"), default=None,
                        help="floating type (default: float32 on the GPU, float64 on NumPy)")
    parser.add_argument("--particles", default=None,
                        help="comma-separated particle counts (default 1e4,1e5,1e6,4e6,1.6e7 on the GPU, "
                             "1e4 on NumPy)")
    parser.add_argument("--case", type=Path, default=None,
                        help="case to scale (default cases/sphere_on_terrain.toml, else sphere_in_box.toml)")
    parser.add_argument("--seconds", type=float, default=1.0, help="stepping time to measure per count (s)")
    parser.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                        help="GPU backend option, to measure one against the defaults (docs/performance.md): "
                             + ", ".join(f"{name}=0|1" for name in SWITCHES) + "; "
                             + ", ".join(f"{name}=NUMBER" for name in NUMBERS))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                        help="set a key of the case before it is scaled, as sph run --set does")
    parser.add_argument("--start-step", type=int, default=0, metavar="STEPS",
                        help="time the windows from this step of the drop on (default 0, its start, before the "
                             "sphere lands; later steps measure the splash)")
    parser.add_argument("--json", type=Path, default=None, help="write the records as JSON")
    parser.add_argument("--plot", type=Path, default=None, help="write iterations/s against particles (PNG)")


def _backend_options() -> tuple[tuple[str, ...], dict]:
    """CupyBackend's keyword options, from its signature: the on/off ones (bool defaults) and the numeric
    ones (int or float defaults) with their types, so that every option the backend takes can be measured."""
    import inspect

    from backends.cupy.backend import CupyBackend, option_names

    parameters = inspect.signature(CupyBackend.__init__).parameters
    defaults = {name: parameters[name].default for name in option_names()}
    switches = tuple(name for name, default in defaults.items() if isinstance(default, bool))
    numbers = {name: type(default) for name, default in defaults.items() if not isinstance(default, bool)}
    return switches, numbers


SWITCHES, NUMBERS = _backend_options()


def _options(items) -> dict:
    options = {}
    for item in items:
        name, _, value = item.partition("=")
        try:
            if name in SWITCHES and value in ("0", "1"):
                options[name] = value == "1"
                continue
            if name in NUMBERS:
                options[name] = NUMBERS[name](value)
                continue
        except ValueError:
            pass
        raise SphError(f"--option {item}: expected NAME=0 or NAME=1 with NAME one of {', '.join(SWITCHES)}, or "
                       f"NAME=NUMBER with NAME one of {', '.join(NUMBERS)}")
    return options


def main(args) -> int:
    if not args.seconds > 0:
        raise SphError(f"--seconds must be positive, got {args.seconds}")
    if args.start_step < 0:
        raise SphError(f"--start-step must be 0 or more steps, got {args.start_step}")
    options = _options(args.option)
    backend = get_backend(args.backend, args.dtype)
    if options:
        if backend.name != "cupy":
            raise SphError("--option applies to the cupy backend only")
        try:
            backend = type(backend)(str(backend.dtype), **options)
        except ValueError as error:
            raise SphError(f"--option: {error}") from None
    if args.particles is not None:
        counts = parse_counts(args.particles)
    else:
        counts = [int(c) for c in DEFAULT_COUNTS] if backend.name == "cupy" else [10_000]

    def progress(record):
        print(f"  {record['particles']:,} particles: {record['steps_per_second']:.1f} steps/s, "
              f"{record['ns_per_particle_step']:.3f} ns per particle-step", file=sys.stderr, flush=True)

    result = run_bench(backend, counts, args.case, seconds=args.seconds, progress=progress,
                       start_step=args.start_step, overrides=parse_overrides(args.overrides))
    print(f"sph bench: {Path(result['case_file']).name} scaled to each count")
    print(format_table(result["records"], result["real_time"]))
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2) + "\n")
    if args.plot is not None:
        plot(result["records"], args.plot)
        print(f"wrote {args.plot}")
    return 0
