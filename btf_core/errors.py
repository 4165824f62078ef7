"""One exception family for the whole core.

Every message names the file (when there is one), the field or value, and what was expected,
so that a user can tell a truncated download from a file written by other software.
"""

from __future__ import annotations


class BTFError(Exception):
    """Base class of every error the core raises on purpose."""


class BTFFormatError(BTFError, ValueError):
    """A file is not what its format says: wrong signature, truncated, inconsistent sizes, NaNs."""

    def __init__(self, message: str, path: str | None = None, field: str | None = None):
        self.path = None if path is None else str(path)
        self.field = field
        prefix = f"{self.path}: " if self.path else ""
        where = f"{field}: " if field else ""
        super().__init__(f"{prefix}{where}{message}")


class BTFValueError(BTFError, ValueError):
    """An argument is out of range or inconsistent with the data it applies to."""


class BTFUnsupportedError(BTFError, NotImplementedError):
    """Valid input that this version of the tool cannot handle (e.g. an exotic colour model)."""


class BTFCancelled(BTFError):
    """A long operation stopped because its cancel flag was set; nothing was written."""
