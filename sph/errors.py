"""Errors that reach the user as one clear message instead of a traceback.

Every failure a user can cause (a bad case file, a missing image, a GPU asked for where there is none, a run
that blows up, an interrupt) raises a subclass of :class:`SphError`. The command line catches exactly this
class, prints its message and exits with its ``exit_code``; anything else is a bug and keeps its traceback.
``sph --debug`` shows the traceback of a SphError too.
"""


class SphError(Exception):
    """A failure caused by input or circumstances, reported to the user without a traceback."""

    exit_code = 2


class CaseError(SphError):
    """A case file that cannot be used: malformed, wrong keys, types or ranges, missing files."""


class BackendUnavailable(SphError):
    """A backend was asked for that cannot run here (no GPU, no CuPy)."""


class DeviceMemoryError(BackendUnavailable):
    """The particles would not fit in the device's free memory (estimated before allocating)."""


class OutputError(SphError):
    """The output folder cannot be written (not a folder, read-only, disk full)."""


class CheckpointError(SphError):
    """A run folder without a usable checkpoint (missing, truncated, corrupt, of another format or case)."""


class SimulationDiverged(SphError):
    """The state became non-finite or particles left the domain; the last good frame and a checkpoint of
    the last good state are kept."""

    exit_code = 3


class RunInterrupted(SphError):
    """SIGINT/SIGTERM stopped the run after a final frame and checkpoint were written.

    The exit code is 128 + the signal number, as shells report a process killed by that signal:
    130 for SIGINT (Ctrl-C), 143 for SIGTERM.
    """

    exit_code = 130

    def __init__(self, message: str, signal_number: int = 2):
        super().__init__(message)
        self.signal_number = signal_number
        self.exit_code = 128 + signal_number
