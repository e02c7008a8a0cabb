"""Errors that reach the user as one clear message instead of a traceback.

Every failure a user can cause (a bad case file, a missing image, a GPU asked for where there is none, a run
that blows up) raises a subclass of :class:`SphError`. The command line catches exactly this class, prints
its message and exits non-zero; anything else is a bug and keeps its traceback.
"""


class SphError(Exception):
    """A failure caused by input or circumstances, reported to the user without a traceback."""

    exit_code = 2


class CaseError(SphError):
    """A case file that cannot be used: malformed, wrong keys, types or ranges, missing files."""


class BackendUnavailable(SphError):
    """A backend was asked for that cannot run here (no GPU, no CuPy)."""


class SimulationDiverged(SphError):
    """The state became non-finite or particles left the domain; the last good frame is kept."""

    exit_code = 3


class RunInterrupted(SphError):
    """SIGINT/SIGTERM stopped the run after a final frame and checkpoint were written."""

    exit_code = 130
