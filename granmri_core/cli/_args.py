"""Parsing of numeric CLI flags, done here (not by argparse) so bad input is one InputError line."""

from __future__ import annotations

import math

from ..errors import InputError

__all__ = ["number"]


def number(flag: str, text: str | None, *, positive: bool = False,
           integer: bool = False) -> float | int | None:
    """Parse ``text`` given to ``flag``: a finite number >= 0 (> 0 if ``positive``).

    Returns ``None`` for ``None``; an ``int`` when ``integer``.

    Raises
    ------
    InputError
        Naming the flag, the text and what was expected.
    """
    if text is None:
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    bad = (not math.isfinite(value) or value < 0 or (positive and value == 0)
           or (integer and value != int(value)))
    if bad:
        expected = ("a positive integer" if integer and positive else
                    "an integer >= 0" if integer else
                    "a finite positive number" if positive else "a finite number >= 0")
        raise InputError(flag, text, expected)
    return int(value) if integer else value
