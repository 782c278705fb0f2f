"""User-facing errors.

Anything a user can cause (bad file, bad flag, bad prompt) raises :class:`UserError` with a
one-line message that names the file (and line) and the problem.  The CLI turns it into
that line on stderr and exit code 2, with no traceback.
"""

from __future__ import annotations

from pathlib import Path


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit code 2."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        super().__init__(where + message)
        self.path = path
        self.line = line
