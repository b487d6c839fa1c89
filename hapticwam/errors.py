"""The workbench's own errors: bad input that the user can fix.

Every error a user can cause by what they pass in -- a dataset, an episode file, a checkpoint,
a trials table, a command-line argument -- is a :class:`WorkbenchError` whose message names
the file, field or argument and what was expected.  The ``hapticwam`` command prints such an
error as one line on stderr and exits with status 2; anything else is a bug and keeps its
traceback.  ``WorkbenchError`` is a ``ValueError``, so code that catches ``ValueError`` still
catches it.
"""
from __future__ import annotations


class WorkbenchError(ValueError):
    """Bad input the user can fix; the message names the file, field or argument."""


class UsageError(WorkbenchError):
    """A bad command-line argument (unknown option, missing value, value out of range)."""
