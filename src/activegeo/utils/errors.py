"""User-facing errors.

Anything a user can cause (bad file, bad flag, bad prompt) raises :class:`UserError` with a
one-line message that names the file (and line) and the problem.  The CLI turns it into
that line on stderr and exit code 2, with no traceback.
"""

from __future__ import annotations

from pathlib import Path

_CONTROL = {c: f"\\x{c:02x}" for c in range(32) if c != 9} | {10: "\\n", 13: "\\r"}


class UserError(Exception):
    """A problem with the user's input: printed as one line, exit code 2."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        where = ""
        if path is not None:
            where = f"{path}"
            if line is not None:
                where += f":{line}"
            where += ": "
        # one line whatever the input: names and values read from files may hold newlines
        text = (where + message).translate(_CONTROL)
        super().__init__(text)
        self.path = path
        self.line = line
