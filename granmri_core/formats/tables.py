"""Result tables: one column spec drives writing and reading every CSV granmri makes.

A table is a CSV with one header row of unit-suffixed column names (``velocity_mm_per_s``),
NaN written as ``nan``, and a JSON sidecar ``path + ".json"`` recording how it was made.
Each column is a :class:`Column`: CSV name, attribute of the result object, factor from SI
to the CSV unit, the unit and a description. :func:`write_table` writes both files atomically
(both or neither); :func:`read_table` reads them back with every value checked, and errors
that name the file, the column and the row (:class:`~granmri_core.errors.FileFormatError`).

Voxel flags are joined by :data:`FLAG_SEPARATOR` (``;``); readers also accept ``|``, which
older ``granmri average`` files used.
"""

from __future__ import annotations

import json
import math
import os
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .._atomic import atomic_paths
from ..errors import FileFormatError, InputError

__all__ = [
    "Column",
    "FLAG_SEPARATOR",
    "join_flags",
    "split_flags",
    "jsonable",
    "frame",
    "write_table",
    "read_csv",
    "read_sidecar",
    "read_table",
    "column_values",
    "to_si",
    "describe",
]

#: Joins the names of several flags of one row.
FLAG_SEPARATOR = ";"
# Separators of files written before there was one: read, never written.
_LEGACY_SEPARATORS = ("|",)
_KINDS = ("float", "int", "flag", "text")


@dataclass(frozen=True)
class Column:
    """One CSV column.

    Attributes
    ----------
    name : str
        Header, unit-suffixed (``position_mm``).
    attribute : str
        Attribute (or mapping key) of the result holding the SI values.
    factor : float
        SI value x ``factor`` = CSV value (``1 / units.MM`` for mm); readers multiply by
        ``1 / factor``.
    unit : str
        The CSV unit in words (``""`` for dimensionless, counts and flags).
    description : str
        What the column holds (recorded in sidecars that describe their columns).
    kind : {"float", "int", "flag", "text"}
        ``int`` columns are written as integers; ``flag`` columns hold flag names joined by
        :data:`FLAG_SEPARATOR`; ``text`` columns hold free text (names), read back as str.
    optional : bool
        Left out when the attribute is ``None``; readers do not require it.
    """

    name: str
    attribute: str
    factor: float = 1.0
    unit: str = ""
    description: str = ""
    kind: str = "float"
    optional: bool = False

    def __post_init__(self) -> None:
        if self.kind not in _KINDS:
            raise InputError("kind", self.kind, f"one of {_KINDS}")


# --------------------------------------------------------------------------- flags, JSON
def join_flags(parts: Iterable[str], ok: str = "ok") -> str:
    """Flag names of one row joined by :data:`FLAG_SEPARATOR`; ``ok`` if there are none."""
    return FLAG_SEPARATOR.join(parts) or ok


def split_flags(text: str) -> list[str]:
    """The flag names of one row (``;``-joined, or ``|``-joined as older files wrote)."""
    text = str(text)
    for old in _LEGACY_SEPARATORS:
        text = text.replace(old, FLAG_SEPARATOR)
    return [part.strip() for part in text.split(FLAG_SEPARATOR) if part.strip()]


def jsonable(obj: Any) -> Any:
    """``obj`` with numpy arrays and scalars as lists and numbers, non-finite floats and
    anything else JSON cannot hold (paths, ...) as strings: strict JSON for every sidecar."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else str(obj)
    if obj is None or isinstance(obj, (str, int)):
        return obj
    return str(obj)


# --------------------------------------------------------------------------- writing
def _get(source: Any, attribute: str) -> Any:
    if isinstance(source, Mapping):
        return source.get(attribute)
    return getattr(source, attribute)


def frame(columns: Sequence[Column], source: Any) -> pd.DataFrame:
    """The table of ``source`` (an object or a mapping of SI arrays) in CSV units.

    Optional columns whose attribute is ``None`` are left out.
    """
    data = {}
    for col in columns:
        value = _get(source, col.attribute)
        if value is None and col.optional:
            continue
        value = np.asarray(value)
        if col.kind == "int":
            value = value.astype(np.int64)
        elif col.kind == "float" and col.factor != 1.0:
            value = value * col.factor
        data[col.name] = value
    return pd.DataFrame(data)


def describe(columns: Sequence[Column], flags: Mapping[str, str] | None = None) -> dict:
    """Column name -> description (with its unit), for a sidecar; flag meanings appended."""
    out = {}
    for col in columns:
        text = col.description
        if col.kind == "flag" and flags:
            text = (f"{text}, '{FLAG_SEPARATOR}'-joined: "
                    + "; ".join(f"{k}: {v}" for k, v in flags.items()))
        out[col.name] = text
    return out


def write_table(path: str | os.PathLike, columns: Sequence[Column], source: Any,
                settings: Mapping[str, Any], *, keep: np.ndarray | None = None,
                float_format: str | None = None, sort_keys: bool = False) -> Path:
    """Write the CSV of ``source`` and its sidecar ``path + ".json"``, atomically.

    Parameters
    ----------
    path : path-like
        The CSV.
    columns : sequence of Column
    source : object or mapping
        Holds the SI arrays (shape (n_row,)) named by the columns' attributes.
    settings : mapping
        Sidecar content (made strict JSON by :func:`jsonable`).
    keep : ndarray of bool, shape (n_row,), optional
        Rows to write (default all).
    float_format : str, optional
        ``%`` format of floats (default: shortest repr, exact).
    sort_keys : bool
        Sort the sidecar's keys.

    Returns
    -------
    Path

    Raises
    ------
    InputError
        The directory does not exist or is not writable, or the path is a directory.
    """
    path = Path(path)
    if not path.parent.resolve().is_dir():
        raise InputError("output", str(path), "a path in an existing directory")
    table = frame(columns, source)
    if keep is not None:
        table = table[np.asarray(keep, dtype=bool)]
    text = json.dumps(jsonable(settings), indent=2, sort_keys=sort_keys) + "\n"
    with atomic_paths(path, Path(str(path) + ".json")) as (tmp_csv, tmp_json):
        table.to_csv(tmp_csv, index=False, na_rep="nan", float_format=float_format)
        tmp_json.write_text(text)
    return path


# --------------------------------------------------------------------------- reading
def read_csv(path: str | os.PathLike, *, what: str = "CSV table", comment: str | None = None,
             max_rows: int | None = None) -> pd.DataFrame:
    """Parse a CSV table with one header row (column names stripped), values unchecked.

    Empty cells and ``nan`` are NaN; a ``flag`` column is text (``""`` where empty).

    Raises
    ------
    FileFormatError
        Missing file, unparsable text, rows longer than the header, more than ``max_rows``
        rows.
    """
    src = str(path)
    if not Path(path).is_file():
        raise FileFormatError("file", "not found", f"an existing {what}", source=src)
    try:
        with warnings.catch_warnings():
            # index_col=False: rows longer than the header must not silently turn their first
            # field into an index and shift every column; pandas warns instead, an error here.
            warnings.simplefilter("error", pd.errors.ParserWarning)
            table = pd.read_csv(path, index_col=False, comment=comment,
                                nrows=None if max_rows is None else max_rows + 1)
    except pd.errors.ParserWarning:
        raise FileFormatError("file", "rows with more fields than the header",
                              "a CSV table with one value per header column", source=src) from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError,
            ValueError) as err:
        raise FileFormatError("file", type(err).__name__, "a CSV table with a header row",
                              source=src) from None
    table.columns = [str(c).strip() for c in table.columns]
    if max_rows is not None and len(table) > max_rows:
        raise FileFormatError("rows", f"> {max_rows}", f"at most {max_rows} rows", src)
    if "flag" in table.columns:
        table["flag"] = table["flag"].fillna("").astype(str)
    return table


def column_values(table: pd.DataFrame, name: str, source: str, *, allow_nan: bool = True,
                  kind: str = "float") -> np.ndarray:
    """Column ``name`` of a table from :func:`read_csv` as float64 (int64 for ``kind="int"``).

    Raises
    ------
    FileFormatError
        Naming the column and ``source:line`` of the first value that is not a number
        (text, inf; NaN too unless ``allow_nan``; a fraction in an ``int`` column).
    """
    raw = table[name]
    values = pd.to_numeric(raw, errors="coerce").to_numpy(dtype=np.float64)
    bad = np.isinf(values)
    if allow_nan and kind != "int":
        bad |= np.isnan(values) & raw.notna().to_numpy()
        expected = "finite numbers"
    else:
        bad |= np.isnan(values)
        expected = "finite numbers in every row"
    if kind == "int":
        bad |= np.isfinite(values) & (values != np.round(values))
        expected = "integers in every row"
    if bad.any():
        first = int(np.flatnonzero(bad)[0])
        row = int(table.index[first]) + 2  # the header is line 1
        raise FileFormatError(name, raw.iloc[first], expected, source=f"{source}:{row}")
    return values.astype(np.int64) if kind == "int" else values


def read_sidecar(path: str | os.PathLike) -> dict:
    """The settings sidecar ``path + ".json"`` of a table (``{}`` if there is none).

    Raises
    ------
    FileFormatError
        Unparsable JSON, or JSON that is not an object.
    """
    side = Path(str(path) + ".json")
    if not side.is_file():
        return {}
    try:
        settings = json.loads(side.read_bytes())
    except (ValueError, UnicodeDecodeError):
        raise FileFormatError("sidecar", "unparsable JSON",
                              "the settings JSON written with the table", str(side)) from None
    if not isinstance(settings, dict):
        raise FileFormatError("sidecar", type(settings).__name__, "a JSON object", str(side))
    return settings


def read_table(path: str | os.PathLike, columns: Sequence[Column], *,
               what: str = "CSV table") -> tuple[pd.DataFrame, dict]:
    """Read a table written by :func:`write_table` with ``columns``, checking every value.

    Returns
    -------
    table : pandas.DataFrame
        In CSV units; the spec's columns as float64 / int64 (NaN allowed in float columns),
        flags as ``;``-joined text; columns outside the spec kept as read.
    settings : dict
        The sidecar (``{}`` if there is none).

    Raises
    ------
    FileFormatError
        Unreadable file or sidecar, a missing required column, a value that is not a number
        (naming column and line).
    """
    src = str(path)
    table = read_csv(path, what=what)
    missing = [c.name for c in columns if not c.optional and c.name not in table.columns]
    if missing:
        raise FileFormatError("columns", list(table.columns)[:6],
                              f"a {what} with columns {missing}", src)
    for col in columns:
        if col.name not in table.columns:
            continue
        if col.kind == "flag":
            table[col.name] = [FLAG_SEPARATOR.join(split_flags(f)) for f in table[col.name]]
        elif col.kind == "text":
            table[col.name] = [str(v) for v in table[col.name]]
        else:
            table[col.name] = column_values(table, col.name, src, kind=col.kind)
    return table, read_sidecar(path)


def to_si(table: pd.DataFrame, columns: Sequence[Column]) -> dict[str, np.ndarray]:
    """Attribute -> SI array of the spec's columns present in a table from :func:`read_table`."""
    out = {}
    for col in columns:
        if col.name not in table.columns:
            continue
        values = table[col.name].to_numpy()
        if col.kind == "float" and col.factor != 1.0:
            values = values * (1.0 / col.factor)
        out[col.attribute] = values
    return out
