"""`granmri average` (not yet available)."""

from __future__ import annotations


def register(subparsers) -> None:
    """Add nothing until the command is implemented."""
