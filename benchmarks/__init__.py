"""granmri benchmarks: speed against accuracy, baselines measured in the same run.

Each ``benchmarks/<topic>.py`` defines ``run(quick: bool = False) -> str``, which
prints its table, writes its PNG under ``benchmarks/results/`` and returns a
Markdown section. ``python -m benchmarks [--quick] [names...]`` runs the topics
that exist and writes ``benchmarks/results/REPORT.md``; ``python -m
benchmarks.<topic>`` runs one.
"""

from __future__ import annotations

__all__ = ["TOPICS"]

#: Benchmark topics in report order; a topic runs only if its module exists.
TOPICS = ("models", "processing", "accuracy", "simulate", "average", "io", "app", "scale",
          "compare")
