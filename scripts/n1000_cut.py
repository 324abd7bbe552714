"""The leader-distance cut (step 0 → last step) of N = 1,000 evaluations: ``python scripts/n1000_cut.py DIR...``.

Each DIR is a run directory whose ``eval/eval.json`` came from ``scarlib-eval run_dir=DIR n_agents=[1000] seeds=16
steps=100 record=false baselines=false`` (docs/learned-fields.md); prints DIR, N, the followers' mean distance to
the leader at step 0 and at the last step (means over the layouts) and the cut, as ``results.py`` computes them.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from results import cut, policy_figures

if __name__ == "__main__":
    missing = 0
    for arg in sys.argv[1:]:
        path = Path(arg) / "eval" / "eval.json"
        if not path.is_file():
            print(f"{arg}  no {path}: evaluate it first (see the docstring)", file=sys.stderr)
            missing += 1
            continue
        figures = policy_figures(json.loads(path.read_text()))
        for n, fig in sorted(figures.items(), key=lambda item: int(item[0])):
            share = cut(fig)
            if share is None:  # not a leader task: there is no leader distance to cut
                print(f"{arg}  N={n}  no leader distance in this evaluation")
                continue
            print(f"{arg}  N={n}  {fig.leader_start:.2f} -> {fig.leader_end:.2f}  cut {100 * share:.1f}%")
    sys.exit(1 if missing else 0)
