"""``sph bench [--backend cupy|numpy] [--particles 1e4,1e5,...] [--json FILE] [--plot FILE.png]``;
``sph bench --case CASE [--set KEY=VALUE] (--steps N | --t-end T) [--json FILE]``.

Without ``--steps``/``--t-end``: iterations per second against particle count on the shipped
sphere-on-terrain case (or ``--case``) scaled to each count at the same spacing and support radius.
With one of them: the case as it is, timed over its own first N steps or up to simulated time T, to set
beside a published run of the same case. sph/bench.py says how each is measured; docs/performance.md has
the figures.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from backends import NAMES, get_backend

from ..bench import DEFAULT_COUNTS, format_case_timing, format_table, parse_counts, plot, run_bench, time_case
from ..errors import OutputError, SphError
from ..io.atomic import write_json_atomic
from .run import parse_overrides

# The options of the scaled benchmark, which a case timed at its own steps does not take.
SCALED_ONLY = (("particles", "--particles"), ("seconds", "--seconds"), ("start_step", "--start-step"),
               ("plot", "--plot"))


def add_arguments(parser) -> None:
    parser.add_argument("--backend", choices=NAMES, default="auto",
                        help="backend to measure (default: auto, the GPU where one works)")
    parser.add_argument("--dtype", choices=("float32", "float64"), default=None,
                        help="floating type (default: float32 on the GPU, float64 on NumPy)")
    parser.add_argument("--particles", default=None,
                        help="comma-separated particle counts (default 1e4,1e5,1e6,4e6,1.6e7 on the GPU, "
                             "1e4 on NumPy)")
    parser.add_argument("--case", type=Path, default=None,
                        help="case to scale (default cases/sphere_on_terrain.toml, else sphere_in_box.toml), "
                             "or, with --steps or --t-end, to time at its own steps")
    length = parser.add_mutually_exclusive_group()
    length.add_argument("--steps", type=int, default=None,
                        help="time the --case as it is over its first STEPS steps (not scaled)")
    length.add_argument("--t-end", type=float, default=None, metavar="SECONDS",
                        help="time the --case as it is up to the first step at or past this simulated time (s)")
    parser.add_argument("--seconds", type=float, default=None,
                        help="stepping time to measure per count (s, default 1)")
    parser.add_argument("--option", action="append", default=[], metavar="NAME=VALUE",
                        help="GPU backend option, to measure one against the defaults (docs/performance.md): "
                             + ", ".join(f"{name}=0|1" for name in SWITCHES) + "; "
                             + ", ".join(f"{name}=NUMBER" for name in NUMBERS))
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                        help="set a key of the case (before it is scaled), as sph run --set does")
    parser.add_argument("--start-step", type=int, default=None, metavar="STEPS",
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
    # An option whose default is None ("chosen by the backend") takes the number type of its annotation.
    annotated = {"int": int, "float": float}
    numbers = {name: type(default) if default is not None
               else annotated[str(parameters[name].annotation).split("|")[0].strip()]
               for name, default in defaults.items() if not isinstance(default, bool)}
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
    timed_case = args.steps is not None or args.t_end is not None
    if timed_case:
        scaled = [flag for name, flag in SCALED_ONLY if getattr(args, name) is not None]
        if scaled:
            raise SphError(f"{', '.join(scaled)}: for the case scaled to particle counts; --steps and --t-end time "
                           "the case as it is, at its own steps: give one kind or the other")
        if args.case is None:
            raise SphError("--steps and --t-end time a case at its own steps: name it with --case CASE.toml")
    seconds = 1.0 if args.seconds is None else args.seconds
    start_step = 0 if args.start_step is None else args.start_step
    if not seconds > 0:
        raise SphError(f"--seconds must be positive, got {seconds}")
    if start_step < 0:
        raise SphError(f"--start-step must be 0 or more steps, got {start_step}")
    options = _options(args.option)
    backend = get_backend(args.backend, args.dtype)
    if options:
        if backend.name != "cupy":
            raise SphError("--option applies to the cupy backend only")
        try:
            backend = type(backend)(str(backend.dtype), **options)
        except ValueError as error:
            raise SphError(f"--option: {error}") from None
    if timed_case:
        return _time_case(args, backend)
    if args.particles is not None:
        counts = parse_counts(args.particles)
    else:
        counts = [int(c) for c in DEFAULT_COUNTS] if backend.name == "cupy" else [10_000]

    def progress(record):
        print(f"  {record['particles']:,} particles: {record['steps_per_second']:.1f} steps/s, "
              f"{record['ns_per_particle_step']:.3f} ns per particle-step", file=sys.stderr, flush=True)

    result = run_bench(backend, counts, args.case, seconds=seconds, progress=progress,
                       start_step=start_step, overrides=parse_overrides(args.overrides))
    print(f"sph bench: {Path(result['case_file']).name} scaled to each count")
    print(format_table(result["records"], result["real_time"]))
    _write_json(args.json, result)
    if args.plot is not None:
        plot(result["records"], args.plot)
        print(f"wrote {args.plot}")
    return 0


def _time_case(args, backend) -> int:
    """``--case CASE --steps N | --t-end T``: the case at its own steps, with a line on stderr every 10 s."""
    last = [time.perf_counter()]

    def progress(steps, sim_time, seconds):
        if time.perf_counter() - last[0] >= 10.0:
            last[0] = time.perf_counter()
            print(f"  step {steps:,}, t = {sim_time:.5g} s, {seconds / steps * 1e3:.4g} ms per step",
                  file=sys.stderr, flush=True)

    def setup_progress(phase, seconds):
        print(f"  set-up: {phase.replace('_', ' ')} {seconds:.3g} s", file=sys.stderr, flush=True)

    result = time_case(backend, args.case, steps=args.steps, t_end=args.t_end,
                       overrides=parse_overrides(args.overrides), progress=progress, setup_progress=setup_progress)
    print(f"sph bench: {format_case_timing(result)}")
    _write_json(args.json, result)
    return 0


def _write_json(path: Path | None, result: dict) -> None:
    """The result as JSON at ``path`` (none: nothing), written whole or not at all."""
    if path is None:
        return
    try:
        write_json_atomic(path, result)
    except OSError as error:
        raise OutputError(f"cannot write {path}: {error.strerror or error}") from None
