"""`granmri examples DIR`: write out the bundled example experiments."""

from __future__ import annotations

from ..examples import bundled_examples, write_examples

__all__ = ["register", "run"]


def register(subparsers) -> None:
    """Add the ``examples`` sub-command."""
    parser = subparsers.add_parser(
        "examples", help="copy the bundled example experiments into a folder",
        description="Copy the bundled example experiments (two DEM scenes of the paper's "
        "Couette cell: DEM averages, simulated cases 1-3, trimmed trajectories, a synthetic "
        "experiment each) into DIR, a new or empty folder. 'granmri serve' without PATHs "
        "serves them where they are installed.")
    parser.add_argument("dir", metavar="DIR", help="new or empty folder to write them to")
    parser.set_defaults(func=run)


def run(args) -> int:
    """Copy the examples; returns the exit status."""
    files = write_examples(args.dir)
    print(f"wrote {len(files)} files of {bundled_examples()} to {args.dir}; e.g. "
          f"granmri process {args.dir}/d060_U41_mu05/experiment.h5 -o profile.csv, "
          f"granmri serve {args.dir}")
    return 0
