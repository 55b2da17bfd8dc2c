"""The suite's error family.

Every error the suite raises because of its input (a missing or corrupt file,
a value out of range, a table without a column, a camera that sees nothing)
is a :class:`MocapError`. The command line prints those, and the operating
system's :class:`OSError` (not found, read-only, disk full), as one line and
exits with status 2; anything else is a bug and shows its traceback.

:class:`MocapError` subclasses :class:`ValueError`, so code that caught the
suite's errors as ``ValueError`` keeps working.
"""

from __future__ import annotations

__all__ = ["MocapError", "MocapKeyError"]


class MocapError(ValueError):
    """Base of the suite's errors about its input; the message names the input and the fault."""


class MocapKeyError(MocapError, KeyError):
    """A name that is not there (a camera, a frame, a marker): also a ``KeyError``.

    ``str()`` gives the message as written (``KeyError`` would quote it).
    """

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""
