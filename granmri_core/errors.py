"""Exceptions raised at granmri's public boundary.

Every error a user can cause by giving bad input is an :class:`InputError`
(a :class:`ValueError`) that names the offending field, the value found and
what was expected; the CLI prints its message as one line and exits with
status 2.
"""

from __future__ import annotations

__all__ = ["GranmriError", "InputError", "FileFormatError"]


def _short(value: object, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class GranmriError(Exception):
    """Base class of every exception granmri raises on purpose."""


class InputError(GranmriError, ValueError):
    """A value given to granmri is invalid.

    Parameters
    ----------
    field : str
        Name of the argument, dataset, attribute or column at fault.
    value : object
        What was found (shortened in the message).
    expected : str
        What was expected, in words.
    source : str, optional
        File (and line) the value came from.
    """

    def __init__(self, field: str, value: object, expected: str, source: str | None = None):
        self.field = field
        self.value = value
        self.expected = expected
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{field} = {_short(value)}: expected {expected}")


class FileFormatError(InputError):
    """A file is not a valid granmri file of the kind requested."""
