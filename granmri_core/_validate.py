"""Argument checks shared by every public boundary, one rule everywhere.

A number is an ``int``, ``float`` or numpy scalar (``np.integer`` / ``np.floating``), finite;
``bool`` is refused everywhere (``True`` is not a voxel size). Every failure is an
:class:`~granmri_core.errors.InputError` naming the argument, the value and the expectation,
as scikit-image's ``_shared/utils.check_nD`` serves its subpackages.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from .errors import InputError

__all__ = ["is_number", "number", "choice", "rng", "seed"]

_NUMBER_TYPES = (int, float, np.integer, np.floating)


def is_number(value: Any) -> bool:
    """True for a finite int, float or numpy scalar that is not a ``bool``."""
    return (isinstance(value, _NUMBER_TYPES) and not isinstance(value, (bool, np.bool_))
            and math.isfinite(value))


def _expected(positive: bool, integer: bool, minimum, maximum) -> str:
    if integer:
        text = ("a positive integer" if positive else
                f"an integer >= {minimum:g}" if minimum is not None else "an integer")
    else:
        text = ("a finite positive number" if positive else
                f"a finite number >= {minimum:g}" if minimum is not None else "a finite number")
    if maximum is not None:
        text += f" <= {maximum:g}"
    return text


def number(name: str, value: Any, *, positive: bool = False, integer: bool = False,
           minimum: float | None = None, maximum: float | None = None,
           allow_none: bool = False, expected: str | None = None,
           source: str | None = None) -> float | int | None:
    """Check that ``value`` is a finite number and return it as ``float`` (``int`` if ``integer``).

    Parameters
    ----------
    name : str
        Argument (or CLI flag) named in the error.
    value : object
        The value to check.
    positive : bool
        Require ``value > 0``.
    integer : bool
        Require an integral value (``3`` or ``3.0``); the result is an ``int``.
    minimum, maximum : float, optional
        Inclusive bounds.
    allow_none : bool
        Return ``None`` for ``None`` instead of refusing it.
    expected : str, optional
        The expectation in words (default: built from the other arguments).
    source : str, optional
        File the value came from.

    Returns
    -------
    float or int or None

    Raises
    ------
    InputError
        A bool, a non-number, NaN/inf, a non-integral value with ``integer``, or a value out of
        bounds.
    """
    if value is None and allow_none:
        return None
    ok = is_number(value)
    if ok:
        ok = not ((positive and value <= 0) or (minimum is not None and value < minimum)
                  or (maximum is not None and value > maximum)
                  or (integer and int(value) != value))
    if not ok:
        text = expected or _expected(positive, integer, minimum, maximum)
        raise InputError(name, value, text + (" (or None)" if allow_none and not expected
                                              else ""), source)
    return int(value) if integer else float(value)


def choice(name: str, value: Any, options: Iterable[Any], *, allow_none: bool = False,
           expected: str | None = None, source: str | None = None) -> Any:
    """Check that ``value`` is one of ``options`` and return it.

    Raises
    ------
    InputError
        ``value`` is not among ``options`` (``None`` only passes with ``allow_none``).
    """
    options = tuple(options)
    if value is None and allow_none:
        return None
    try:
        ok = value in options and not isinstance(value, (bool, np.bool_))
    except (TypeError, ValueError):  # unhashable, incomparable, an array
        ok = False
    if not ok:
        raise InputError(name, value, expected or f"one of {options}", source)
    return value


def seed(name: str, value: Any) -> int | None:
    """A random seed: ``None`` or an integer >= 0 (``bool`` refused).

    Raises
    ------
    InputError
    """
    return number(name, value, integer=True, minimum=0, allow_none=True,
                  expected="an integer >= 0")


def rng(value: Any, name: str = "rng") -> np.random.Generator:
    """``np.random.default_rng`` of a Generator (returned as is), a BitGenerator or SeedSequence,
    a seed (integer >= 0) or ``None``.

    Raises
    ------
    InputError
        Anything else (a bool, a negative or non-integral number, a string).
    """
    if isinstance(value, np.random.Generator):
        return value
    if isinstance(value, (np.random.SeedSequence, np.random.BitGenerator)):
        return np.random.default_rng(value)
    number(name, value, integer=True, minimum=0, allow_none=True,
           expected="a numpy.random.Generator, an integer seed >= 0 or None")
    return np.random.default_rng(None if value is None else int(value))
