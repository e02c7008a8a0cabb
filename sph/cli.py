"""The ``sph`` command: ``run``, and the commands later modules register (compare, bench, render, validate).

Each command lives in ``sph/commands/<name>.py`` with ``add_arguments(parser)`` and ``main(args) -> int``.
A :class:`~sph.errors.SphError` becomes one line on stderr and a non-zero exit; ``--debug`` shows the
traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import SphError

COMMANDS = {
    "run": "run a case file and write a VTK particle series",
    "compare": "run the reference and the GPU backend side by side and report their differences",
    "bench": "measure SPH iterations per second against particle count",
    "render": "render a run folder to PNG/GIF/MP4 with pyvista",
    "validate": "compare a run with analytic or published results",
}


def _available_commands():
    for name, help_text in COMMANDS.items():
        try:
            module = importlib.import_module(f"sph.commands.{name}")
        except ModuleNotFoundError as error:
            if error.name == f"sph.commands.{name}":
                continue  # not built yet
            raise
        yield name, help_text, module


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sph", description="SPH fluid simulation on GPU (CuPy) or CPU (NumPy)")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of errors")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"sph {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text, module in _available_commands():
        command = sub.add_parser(name, help=help_text, description=help_text)
        command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                             help="show tracebacks of errors")
        module.add_arguments(command)
        command.set_defaults(handler=module.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 2
    try:
        return int(args.handler(args) or 0)
    except SphError as error:
        if args.debug:
            raise
        print(f"sph {args.command}: error: {error}", file=sys.stderr)
        return error.exit_code
    except MemoryError:
        if args.debug:
            raise
        print(f"sph {args.command}: error: out of memory; use fewer particles (a larger fluid.spacing) "
              "or a smaller domain", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if args.debug:
            raise
        print(f"sph {args.command}: interrupted", file=sys.stderr)
        return 130
