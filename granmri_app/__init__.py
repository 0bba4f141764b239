"""Source-tree stand-in for the installed package ``granmri_app`` (the ``app/`` folder).

Not installed: wheels and ``pip install -e .`` map the repository's ``app/`` folder to
``granmri_app`` themselves (``package-dir`` in pyproject.toml). This file only lets a checkout
used through ``PYTHONPATH`` (or ``python -m`` from the repository root) import ``granmri_app``
from its own ``app/`` folder: submodules are looked up there, and ``app/__init__.py`` runs here.
"""

from pathlib import Path as _Path

__path__ = [str(_Path(__file__).resolve().parent.parent / "app")]
_init = _Path(__path__[0]) / "__init__.py"
exec(compile(_init.read_text(encoding="utf-8"), str(_init), "exec"))  # noqa: S102
del _Path, _init
