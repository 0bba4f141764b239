"""Shared helpers of the benchmarks: timing, Markdown tables, output files."""

from __future__ import annotations

import os
import subprocess
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from granmri_core._atomic import atomic_path

__all__ = ["against_baseline", "baseline_tree", "run_in_tree", "best_time", "best_times", "fmt",
           "markdown_table", "pyplot", "results_dir", "save_figure", "write_text"]


def best_time(func: Callable[[], object], *, repeat: int = 5, min_time: float = 0.05,
              max_number: int = 10_000) -> float:
    """Best-of-``repeat`` wall time of one call of ``func``, in seconds.

    Fast calls are looped ``number`` times per measurement so that each
    measurement lasts at least ``min_time`` (timer resolution and call overhead
    then stop mattering); the best of ``repeat`` measurements is the least
    disturbed by other load on the machine. One untimed warm-up call comes first.
    """
    func()
    number = 1
    while True:
        start = time.perf_counter()
        for _ in range(number):
            func()
        elapsed = time.perf_counter() - start
        if elapsed >= min_time or number >= max_number:
            break
        number = min(max_number, max(2 * number, int(number * 1.2 * min_time / max(elapsed, 1e-9))))
    best = elapsed / number
    for _ in range(repeat - 1):
        start = time.perf_counter()
        for _ in range(number):
            func()
        best = min(best, (time.perf_counter() - start) / number)
    return best


def best_times(funcs: Sequence[Callable[[], object]], *, repeat: int = 7) -> list[float]:
    """Best-of-``repeat`` wall time of each of ``funcs``, measured interleaved.

    For ratios (a method against its baseline): each round times every function
    once, back to back, so a burst of load elsewhere on the machine hits all of
    them alike instead of biasing whichever happened to run during it.
    """
    for func in funcs:
        func()
    best = [float("inf")] * len(funcs)
    for _ in range(repeat):
        for i, func in enumerate(funcs):
            start = time.perf_counter()
            func()
            best[i] = min(best[i], time.perf_counter() - start)
    return best


def fmt(value: float, digits: int = 3) -> str:
    """Compact number for tables: ``1.23e-12``, ``0.259``, ``4.5e+06``."""
    if value != value:  # NaN
        return "nan"
    if value == 0:
        return "0"
    if abs(value) >= 1e5 or abs(value) < 1e-3:
        return f"{value:.{digits - 1}e}"
    return f"{value:.{digits}g}"


def markdown_table(headers: Sequence[str], rows: Sequence[Sequence[object]],
                   align: str | None = None) -> str:
    """A GitHub Markdown table; ``align`` is one letter per column (``l``/``r``/``c``)."""
    cells = [[str(h) for h in headers]] + [[str(c) for c in row] for row in rows]
    n_col = len(headers)
    if any(len(row) != n_col for row in cells):
        raise ValueError("every row needs one cell per header")
    align = align or "l" + "r" * (n_col - 1)
    widths = [max(3, *(len(row[i]) for row in cells)) for i in range(n_col)]
    rule = {"l": lambda w: ":" + "-" * (w - 1), "r": lambda w: "-" * (w - 1) + ":",
            "c": lambda w: ":" + "-" * (w - 2) + ":"}

    def line(row):
        return "| " + " | ".join(c.ljust(w) if a == "l" else c.rjust(w)
                                 for c, w, a in zip(row, widths, align, strict=True)) + " |"

    out = [line(cells[0]), "| " + " | ".join(rule[a](w) for a, w in zip(align, widths,
                                                                         strict=True)) + " |"]
    out += [line(row) for row in cells[1:]]
    return "\n".join(out)


def results_dir() -> Path:
    """``benchmarks/results/`` (created if missing)."""
    path = Path(__file__).resolve().parent / "results"
    path.mkdir(parents=True, exist_ok=True)
    return path


def save_figure(fig, name: str) -> Path:
    """Save a matplotlib figure as ``results/<name>`` (PNG, atomically) and close it."""
    plt = pyplot()
    target = results_dir() / name
    with atomic_path(target) as tmp:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return target


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def baseline_tree(ref: str) -> Path | None:
    """Extract ``granmri_core`` of git revision ``ref`` into a temporary folder.

    Returns the folder (put it first on PYTHONPATH to import that revision), or None if
    this is not a git checkout or ``ref`` does not exist. The folder lives until exit.
    """
    repo = Path(__file__).resolve().parent.parent
    try:
        blob = subprocess.run(["git", "archive", "--format=tar", ref, "granmri_core"],
                              cwd=repo, capture_output=True, check=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    tmp = tempfile.TemporaryDirectory(prefix=f"granmri-{ref.replace('/', '_')}-")
    baseline_tree._keep = getattr(baseline_tree, "_keep", []) + [tmp]   # removed at exit
    with tempfile.TemporaryFile() as fh:
        fh.write(blob)
        fh.seek(0)
        with tarfile.open(fileobj=fh) as tar:
            tar.extractall(tmp.name, filter="data")
    return Path(tmp.name)


def run_in_tree(tree: Path, func: str, *args) -> None:
    """Call ``benchmarks.<module>.<func>(*args)`` in a subprocess importing ``tree``'s
    granmri_core (this checkout's benchmarks package; ``args`` are str/int/float)."""
    repo = Path(__file__).resolve().parent.parent
    module, name = func.rsplit(".", 1)
    code = (f"import granmri_core, {module} as m; "
            f"assert granmri_core.__file__.startswith({str(tree)!r}), granmri_core.__file__; "
            f"m.{name}(*{args!r})")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), str(repo)]))
    # cwd = tree: "python -c" puts the working directory first on sys.path
    subprocess.run([sys.executable, "-c", code], env=env, check=True, cwd=tree)


def against_baseline(func: str, quick: bool, baseline: str | None):
    """Run ``benchmarks.<module>.<func>(npz_path, quick)`` here and in ``baseline``'s tree.

    Returns the two saved npz files as dicts (``old`` None without a baseline) and the
    baseline actually used (None if it could not be extracted): both timed in the same run.
    """
    repo = Path(__file__).resolve().parent.parent
    with tempfile.TemporaryDirectory() as tmp:
        new_path, old_path = os.path.join(tmp, "new.npz"), os.path.join(tmp, "old.npz")
        tree = baseline_tree(baseline) if baseline else None
        if tree is not None:
            run_in_tree(tree, func, old_path, int(quick))
        # this tree in a fresh process too: timed in the harness's own process (grown by every
        # benchmark before it) the same code measured up to 15 % slower than in a new one
        run_in_tree(repo, func, new_path, int(quick))
        new = dict(np.load(new_path))
        old = dict(np.load(old_path)) if tree is not None else None
    return new, old, (baseline if tree is not None else None)
