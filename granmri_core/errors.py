"""Exceptions raised at granmri's public boundary.

Every error a user can cause by giving bad input is an :class:`InputError`
(a :class:`ValueError`) that names the offending field, the value found and
what was expected; the CLI prints its message as one line and exits with
status 2.
"""

from __future__ import annotations

__all__ = ["GranmriError", "InputError", "FileFormatError", "Cancelled"]


def _short(value: object, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _oneline(text: str) -> str:
    """``text`` with control characters (newlines in file names or file content) escaped,
    so that a message is always exactly one line."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii")
                   for c in text)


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
        where = f"{_oneline(str(source))}: " if source else ""
        super().__init__(f"{where}{_oneline(str(field))} = {_short(value)}: "
                         f"expected {_oneline(str(expected))}")

    def __reduce__(self):
        # Rebuild from the fields, not the message: errors raised in Dask worker processes
        # must unpickle on the client as the same InputError / FileFormatError.
        return type(self), (self.field, self.value, self.expected, self.source)


class FileFormatError(InputError):
    """A file is not a valid granmri file of the kind requested."""


class Cancelled(GranmriError):
    """The caller cancelled a running computation (nothing of it is kept or written).

    Raised by the computations that take a ``cancel`` hook (:func:`granmri_core.compare`, the
    dashboard's chunked runs) at their next check once it is set.

    Parameters
    ----------
    what : str
        What was cancelled, for the message ("comparison cancelled").
    """

    def __init__(self, what: str = "computation"):
        self.what = what
        super().__init__(f"{what} cancelled")

    def __reduce__(self):
        # as InputError: rebuilt from its field, not from the message
        return type(self), (self.what,)
