"""The leader-distance cut (step 0 → last step) of N = 1,000 evaluations: ``python scripts/n1000_cut.py DIR...``.

Each DIR is a run directory whose ``eval/eval.json`` came from ``scarlib-eval run_dir=DIR n_agents=[1000] seeds=16
steps=100 record=false baselines=false`` (docs/learned-fields.md); prints DIR, N, the mean over the layouts of the
followers' mean distance to the leader at step 0 and at the last step, and the relative cut.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np


def cut(run_dir: Path) -> list[tuple[int, float, float, float]]:
    """``(N, start, end, cut %)`` per N of the run's evaluation."""
    data = json.loads((run_dir / "eval" / "eval.json").read_text())
    rows = []
    for n in sorted({int(r["n_agents"]) for r in data["results"]}):
        series = np.array([r["series"]["leader_distance_mean"] for r in data["results"] if int(r["n_agents"]) == n])
        start, end = float(series[:, 0].mean()), float(series[:, -1].mean())
        rows.append((n, start, end, 100.0 * (start - end) / start))
    return rows


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        for n, start, end, pct in cut(Path(arg)):
            print(f"{arg}  N={n}  {start:.2f} -> {end:.2f}  cut {pct:.1f}%")
