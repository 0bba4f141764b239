"""Reader of LAMMPS / LIGGGHTS ``dump custom`` text files (plain or gzip).

A dump is a sequence of frames, each a header (``ITEM: TIMESTEP``, ``ITEM: NUMBER OF
ATOMS``, ``ITEM: BOX BOUNDS``, optionally ``ITEM: TIME`` and ``ITEM: UNITS``) and an
``ITEM: ATOMS <columns>`` block of one line per atom. The file is read through a byte
buffer refilled in 16 MB chunks; each atom block is cut at the next ``ITEM:`` line with one
C-level search and parsed by pandas' C reader, so memory is bounded by one frame and no
Python code runs per atom. Every error names the file and line.
"""

from __future__ import annotations

import gzip
import io as _io
import math
import os
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import FileFormatError

__all__ = ["DumpFrame", "read_dump_frames", "first_timestep"]

_CHUNK = 1 << 24


@dataclass
class DumpFrame:
    """One frame of a dump file.

    Attributes
    ----------
    source : str
        File name.
    line : int
        Line of the frame's first ``ITEM:`` header (1-based).
    timestep : int
        ``ITEM: TIMESTEP`` (a step count).
    time : float or None
        ``ITEM: TIME``, s, when the dump has it.
    n_atoms : int
    box : ndarray, shape (3, 2) or (3, 3)
        ``ITEM: BOX BOUNDS`` rows (lo, hi[, tilt]), m.
    columns : tuple of str
        ``ITEM: ATOMS`` column names.
    data : ndarray, shape (n_atoms, len(columns)), or None
        Atom rows in file order (None when the frame was skipped unparsed).
    data_line : int
        Line of the first atom row.
    """

    source: str
    line: int
    timestep: int
    time: float | None
    n_atoms: int
    box: np.ndarray
    columns: tuple[str, ...]
    data: np.ndarray | None
    data_line: int

    def column(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]


# --------------------------------------------------------------------------- reading
class _Buffer:
    """Line-oriented access to a (gzip or plain) file through a refilled byte buffer."""

    def __init__(self, path: str):
        self.path = path
        if not Path(path).is_file():
            raise FileFormatError("file", "not found", "an existing LAMMPS dump file", source=path)
        with open(path, "rb") as fh:
            magic = fh.read(2)
        self.fh = gzip.open(path, "rb") if magic == b"\x1f\x8b" else open(path, "rb")  # noqa: SIM115
        self.buf = b""
        self.pos = 0
        self.line = 1
        self.eof = False

    def close(self) -> None:
        self.fh.close()

    def _fill(self) -> bool:
        if self.eof:
            return False
        try:
            data = self.fh.read(_CHUNK)
        except (EOFError, OSError, zlib.error) as err:
            raise FileFormatError("file", f"unreadable after line {self.line} ({err})",
                                  "a complete dump (gzip stream truncated?)",
                                  source=f"{self.path}:{self.line}") from None
        if not data:
            self.eof = True
            return False
        self.buf = self.buf[self.pos:] + data
        self.pos = 0
        return True

    def readline(self) -> bytes | None:
        while True:
            end = self.buf.find(b"\n", self.pos)
            if end >= 0:
                out = self.buf[self.pos:end]
                self.pos = end + 1
                self.line += 1
                return out.rstrip(b"\r")
            if not self._fill():
                if self.pos >= len(self.buf):
                    return None
                out = self.buf[self.pos:]
                self.pos = len(self.buf)
                self.line += 1
                return out.rstrip(b"\r")

    def read_block(self) -> tuple[bytes, int]:
        """Bytes from the current line up to the next line starting with ``ITEM:`` (or EOF),
        and their number of lines."""
        while len(self.buf) - self.pos < 5 and self._fill():
            pass
        if self.buf.startswith(b"ITEM:", self.pos):
            return b"", 0
        searched = 0  # bytes after self.pos already searched (survives refills)
        while True:
            end = self.buf.find(b"\nITEM:", self.pos + searched)
            if end >= 0:
                block = self.buf[self.pos:end + 1]
                self.pos = end + 1
                break
            searched = max(len(self.buf) - self.pos - 5, 0)
            if not self._fill():
                block = self.buf[self.pos:]
                self.pos = len(self.buf)
                break
        newlines = block.count(b"\n")
        self.line += newlines
        return block, newlines + (1 if block and not block.endswith(b"\n") else 0)


def _header_error(path, line, what, expected):
    return FileFormatError("frame header", what, expected, source=f"{path}:{line}")


def _header_line(buf: _Buffer, item: str, start: int) -> bytes:
    raw = buf.readline()
    if raw is None:
        raise _header_error(buf.path, start, f"ITEM: {item} cut at end of file (line {buf.line})",
                            "a complete frame header (file truncated?)")
    return raw


def _int_value(buf: _Buffer, item: str, start: int) -> int:
    raw = _header_line(buf, item, start)
    try:
        return int(raw.split()[0])
    except (ValueError, IndexError):
        raise _header_error(buf.path, buf.line - 1, f"ITEM: {item} value {raw[:40]!r}",
                            "an integer") from None


def _read_header(buf: _Buffer):
    """Parse one frame header; return None at a clean end of file."""
    first = buf.readline()
    while first is not None and not first.strip():
        first = buf.readline()
    if first is None:
        return None
    start = buf.line - 1
    head = {"line": start, "time": None, "timestep": None, "n_atoms": None, "box": None}
    text = first
    while True:
        if not text.startswith(b"ITEM:"):
            raise _header_error(buf.path, buf.line - 1, text[:60].decode(errors="replace"),
                                "an 'ITEM:' line (ragged or extra atom rows?)")
        item = text[5:].decode(errors="replace").strip()
        if item == "TIMESTEP":
            head["timestep"] = _int_value(buf, item, start)
        elif item == "NUMBER OF ATOMS":
            head["n_atoms"] = _int_value(buf, item, start)
        elif item == "TIME":
            raw = _header_line(buf, item, start)
            try:
                head["time"] = float(raw.split()[0])
            except (ValueError, IndexError):
                raise _header_error(buf.path, buf.line - 1, f"ITEM: TIME value {raw!r}",
                                    "a number (s)") from None
        elif item == "UNITS":
            units = _header_line(buf, item, start).decode(errors="replace").strip()
            if units != "si":
                raise FileFormatError("ITEM: UNITS", units, "'si' (lengths in m, times in s)",
                                      source=f"{buf.path}:{buf.line - 1}")
        elif item.startswith("BOX BOUNDS"):
            rows = []
            for _ in range(3):
                raw = _header_line(buf, item, start)
                try:
                    rows.append([float(v) for v in raw.split()])
                except ValueError:
                    raise _header_error(buf.path, buf.line - 1, f"box bounds row {raw!r}",
                                        "2 or 3 numbers") from None
            if len({len(r) for r in rows}) != 1 or len(rows[0]) not in (2, 3):
                raise _header_error(buf.path, buf.line - 1, "box bounds rows",
                                    "2 or 3 numbers each")
            head["box"] = np.array(rows)
        elif item.startswith("ATOMS"):
            columns = tuple(item[5:].split())
            for key in ("timestep", "n_atoms"):
                if head[key] is None:
                    name = "TIMESTEP" if key == "timestep" else "NUMBER OF ATOMS"
                    raise _header_error(buf.path, start, f"no ITEM: {name}", "ITEM: TIMESTEP "
                                        "and ITEM: NUMBER OF ATOMS before ITEM: ATOMS")
            if len(set(columns)) != len(columns):
                raise FileFormatError("ITEM: ATOMS", " ".join(columns), "unique column names",
                                      source=f"{buf.path}:{buf.line - 1}")
            head["columns"] = columns
            return head
        else:
            raise _header_error(buf.path, buf.line - 1, f"ITEM: {item}",
                                "a per-atom 'dump custom' item (TIMESTEP, TIME, UNITS, "
                                "NUMBER OF ATOMS, BOX BOUNDS, ATOMS)")
        text = buf.readline()
        if text is None:
            raise _header_error(buf.path, start, f"header ends at end of file (line {buf.line})",
                                "a complete frame header ending in ITEM: ATOMS (file truncated?)")


def _ragged(block: bytes, n_cols: int, path: str, line0: int) -> FileFormatError:
    """The error for the first row of ``block`` that is not n_cols numbers (error path only)."""
    for i, text in enumerate(block.splitlines()):
        tokens = text.split()
        if len(tokens) != n_cols:
            return FileFormatError("atom row", f"{len(tokens)} fields", f"{n_cols} (one per ITEM: "
                                   "ATOMS column; ragged row or truncated frame)",
                                   source=f"{path}:{line0 + i}")
        try:
            [float(v) for v in tokens]
        except ValueError:
            return FileFormatError("atom row", text[:60].decode(errors="replace"),
                                   "numbers only", source=f"{path}:{line0 + i}")
        if any(math.isnan(float(v)) for v in tokens):
            return FileFormatError("atom row", text[:60].decode(errors="replace"),
                                   "finite numbers (nan found)", source=f"{path}:{line0 + i}")
    return FileFormatError("atom rows", "unparseable", f"{n_cols} numbers per row",
                           source=f"{path}:{line0}")


def _parse_block(block: bytes, n_cols: int, path: str, line0: int) -> np.ndarray:
    """Atom rows of one frame as float64 (n_rows, n_cols); errors name file and line."""
    if not block or block.isspace():
        return np.empty((0, n_cols))
    first_end = block.find(b"\n")
    first = block[:first_end if first_end >= 0 else len(block)]
    # LAMMPS writes single spaces (and a trailing one); padded formats need the
    # whitespace tokenizer, which is also C
    padded = first.startswith((b" ", b"\t")) or b"  " in first.rstrip() or b"\t" in first
    try:
        frame = pd.read_csv(_io.BytesIO(block), sep=r"\s+" if padded else " ", header=None,
                            engine="c", dtype=np.float64, skip_blank_lines=False,
                            low_memory=False)
    except (pd.errors.ParserError, ValueError):
        raise _ragged(block, n_cols, path, line0) from None
    data = frame.to_numpy()
    if data.shape[1] == n_cols + 1 and np.all(np.isnan(data[:, -1])):
        data = data[:, :n_cols]  # the trailing space LAMMPS writes after the last column
    if data.shape[1] != n_cols or np.isnan(data).any():
        raise _ragged(block, n_cols, path, line0)
    return data


def read_dump_frames(path: str | os.PathLike, *, parse=None) -> Iterator[DumpFrame]:
    """Iterate over the frames of one dump file.

    Parameters
    ----------
    path : str or PathLike
        Text dump, optionally gzip-compressed.
    parse : callable, optional
        ``parse(timestep, time) -> bool``; frames for which it is False are skipped without
        parsing their atom rows (``data`` is None; the row count is still checked).

    Raises
    ------
    FileFormatError
        Naming file and line: malformed or truncated header, wrong number of atom rows
        (truncated last frame), ragged or non-numeric rows, units other than SI.
    """
    src = str(path)
    buf = _Buffer(src)
    try:
        while True:
            head = _read_header(buf)
            if head is None:
                return
            data_line = buf.line
            block, n_lines = buf.read_block()
            if n_lines != head["n_atoms"]:
                at_end = buf.eof and buf.pos >= len(buf.buf)
                what = "truncated last frame" if at_end and n_lines < head["n_atoms"] else "frame"
                raise FileFormatError("atom rows", f"{what}: {n_lines} row(s)",
                                      f"{head['n_atoms']} (ITEM: NUMBER OF ATOMS)",
                                      source=f"{src}:{head['line']}")
            columns = head["columns"]
            data = None
            if parse is None or parse(head["timestep"], head["time"]):
                data = _parse_block(block, len(columns), src, data_line)
                if data.shape[0] != head["n_atoms"]:
                    raise FileFormatError("atom rows", f"{data.shape[0]} row(s)",
                                          f"{head['n_atoms']} (ITEM: NUMBER OF ATOMS)",
                                          source=f"{src}:{head['line']}")
            box = head["box"] if head["box"] is not None else np.full((3, 2), np.nan)
            yield DumpFrame(src, head["line"], head["timestep"], head["time"], head["n_atoms"],
                            box, columns, data, data_line)
    finally:
        buf.close()


def first_timestep(path: str | os.PathLike) -> int:
    """``ITEM: TIMESTEP`` of the first frame of a dump (reads its header only)."""
    path = str(path)
    buf = _Buffer(path)
    try:
        head = _read_header(buf)
    finally:
        buf.close()
    if head is None:
        raise FileFormatError("file", "empty", "at least one dump frame", source=path)
    return head["timestep"]
