"""One module per ``sph`` subcommand, each with ``add_arguments(parser)`` and ``main(args)``."""
