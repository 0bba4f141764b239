"""The bundled example experiments: where they are, and a copy for the user (``granmri examples``).

A wheel carries ``example_experiments/`` as package data (``granmri_core/example_experiments``);
a source tree, or an editable install of one, has it at the repository root. Either way
:func:`bundled_examples` finds it, ``granmri serve`` without PATHs serves it, and
:func:`write_examples` copies it into a folder of the user's (installed package data should
be treated as read-only).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

from .errors import InputError

__all__ = ["bundled_examples", "write_examples"]

_NAME = "example_experiments"


def bundled_examples() -> Path:
    """The folder of the bundled example experiments.

    Returns
    -------
    Path
        The installed package data if present, else the source tree's folder (which may be
        absent, e.g. in a build without the examples: check ``.is_dir()``).
    """
    here = Path(__file__).resolve().parent
    installed = here / _NAME
    return installed if installed.is_dir() else here.parent / _NAME


def write_examples(dest: str | os.PathLike) -> list[Path]:
    """Copy the bundled examples into ``dest``, a new or empty folder, all or nothing.

    The copy is made in a temporary folder beside ``dest`` and renamed into place when
    complete, so an error or interrupt leaves ``dest`` as it was.

    Returns
    -------
    list of Path
        The files written, sorted.

    Raises
    ------
    InputError
        If the examples are missing, ``dest`` is a file or a non-empty folder, or its parent
        folder does not exist.
    """
    src = bundled_examples()
    if not src.is_dir():
        raise InputError("examples", str(src), "the bundled example folder (reinstall granmri)")
    out = Path(dest)
    if out.exists() and not (out.is_dir() and not any(out.iterdir())):
        raise InputError("DIR", str(out), "a new or empty folder (nothing is overwritten)")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise InputError("DIR", str(out), "a folder in an existing directory")
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=parent))
    try:
        shutil.copytree(src, tmp, dirs_exist_ok=True, copy_function=shutil.copy2,
                        ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
        os.chmod(tmp, 0o777 & ~_umask())
        os.rename(tmp, out)  # atomic; replaces an empty folder
    except BaseException:
        with contextlib.suppress(OSError):
            shutil.rmtree(tmp)
        raise
    return sorted(p for p in out.rglob("*") if p.is_file())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
