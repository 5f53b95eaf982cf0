"""The project's error types.  Each is raised on purpose, with a one-line message that names the
problem (key, file, value) and the fix; ``sfs-jax`` prints that line and exits with status 2.
Any other exception is a bug: the command line shows its traceback and asks for a report.

This module imports nothing, so that the command line can catch these before JAX is loaded.
"""

from __future__ import annotations

__all__ = ["InputError", "OutputPathError"]


class InputError(ValueError):
    """A problem with what the user gave: a config key, a file, an array, a parameter."""


class OutputPathError(InputError):
    """The output folder cannot be written: its parent is a file, it is not writable, or it is a
    file that ``--overwrite`` would replace by a folder."""
