"""User-facing errors.

A :class:`TdemError` is a mistake in what the user gave us (a scene key, a
file, a value). Its message is one line that says what is wrong, where, and
how to fix it. The command line prints it without a traceback and exits 2.
"""


class TdemError(Exception):
    """An input error the user can fix; ``str(err)`` is the whole message."""

    exit_code = 2


class SceneError(TdemError):
    """A scene file or override is invalid."""


class DataError(TdemError):
    """A measured-data or study file cannot be read."""


class SimulationAborted(TdemError):
    """A run stopped early (blow-up, interruption); partial outputs are marked incomplete."""

    exit_code = 3


class BackendError(TdemError):
    """The chosen backend cannot compile or run the kernels in the chosen precision."""
