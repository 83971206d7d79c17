"""The error tree of graphcal.

Every error a user can cause (a bad file, a bad setting) is a :class:`GraphcalError` whose message
is one line that names the file or key and says how to fix it. The CLI turns these into a red line
and exit code 1; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class GraphcalError(Exception):
    """Base of every error graphcal raises on purpose."""


class ConfigError(GraphcalError):
    """A setting in a project or config file is unknown, missing or out of range."""


class InputError(GraphcalError):
    """An input file is missing, truncated, malformed or inconsistent with the others."""


class GeoreferenceError(GraphcalError):
    """Points cannot be (un)georeferenced: shots outside the trajectory, in a gap, bad CRS."""


class SolverError(GraphcalError):
    """The adjustment cannot be set up or did not converge to a usable answer."""


class OutputError(GraphcalError):
    """An output cannot be written (exists without --force, inside the input folder, ...)."""
