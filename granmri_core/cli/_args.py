"""What every sub-command parses and checks the same way: numeric flags, seeds, output paths.

Numbers are parsed here (not by argparse) so bad input is one InputError line; the rule
itself is :func:`granmri_core._validate.number`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path

from .. import _validate
from ..errors import InputError

__all__ = ["number", "seed", "check_output"]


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
    expected = ("a positive integer" if integer and positive else
                "an integer >= 0" if integer else
                "a finite positive number" if positive else "a finite number >= 0")
    try:
        return _validate.number(flag, value, positive=positive, integer=integer, minimum=0,
                                expected=expected)
    except InputError:
        raise InputError(flag, text, expected) from None  # the text given, not its float


def seed(flag: str, text: str | None) -> int | None:
    """Parse a ``--seed``: ``None`` or an integer >= 0.

    Raises
    ------
    InputError
    """
    if text is None:
        return None
    try:
        return _validate.seed(flag, int(text))
    except (ValueError, InputError):
        raise InputError(flag, text, "an integer >= 0") from None


def check_output(output: str | os.PathLike, inputs: Sequence[str | os.PathLike], *,
                 sidecar: bool = False, flag: str = "--output") -> Path:
    """Refuse an output path that cannot be written or would overwrite an input.

    ``sidecar``: the command also writes ``output + ".json"``, which must not be an input
    either. Returns the output as a Path.

    Raises
    ------
    InputError
        The directory does not exist, the output is a directory, or it is one of ``inputs``.
    """
    out = Path(output)
    if not out.parent.resolve().is_dir():
        raise InputError(flag, str(out), "a path in an existing directory")
    if out.is_dir():
        raise InputError(flag, str(out), "a file path, not a directory")
    targets = [out, Path(str(out) + ".json")] if sidecar else [out]
    for target in targets:
        for src in inputs:
            if target.exists() and Path(src).exists() and os.path.samefile(target, src):
                raise InputError(flag, str(out), f"a path other than the input {src} "
                                 "(inputs are never modified)")
    return out
