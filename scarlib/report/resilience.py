"""The resilience section of a report: how the evaluated runs recovered from the perturbation their
``eval/eval.json`` was written under (``scarlib-eval kill_fraction=... kill_step=...``, ``add_agents=...``,
``message_loss=...``, ``clock_jitter=...``; :mod:`scarlib.evaluate.resilience`).

Per run (one training seed) and N, from eval.json's ``results`` entries at that N (one per evaluation layout):

- ``layouts``: how many entries; ``reconverged``: how many have a ``reconvergence_steps`` (not null);
- ``reconvergence_steps``: its mean over the layouts that re-converged (None: none did, or only loss / jitter);
- ``quality_after``: the mean of ``quality_after`` (the main metric at the end over the unperturbed episode's) over
  the layouts that have one;
- ``final``: the mean of the main metric (``perturbation.main_metric``) at the end over the layouts.

Per group, perturbation and N: mean ± std (ddof=1) over the group's runs of each of these, ``reconverged`` as
the share ``reconverged / layouts`` of each run. A run evaluated without a perturbation is not in the section.

:func:`compute` makes the numbers (report.json's ``resilience``); :func:`section` writes them and one figure per
N (``report_figures/resilience_n<N>.png``) through an :class:`~scarlib.report.safety.OutputDir`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from scarlib.report import aggregate as agg
from scarlib.report.collect import Run
from scarlib.report.markdown import fmt, rel, table
from scarlib.report.plots import plot_resilience
from scarlib.report.safety import OutputDir, slug

TITLE = "## Resilience (re-convergence after the evaluation's perturbation)"
#: eval.json's ``perturbation`` entries that describe the run's world, not the perturbation itself
_NOT_OPTIONS = ("step", "main_metric")


def perturbation_label(ev: dict[str, Any] | None) -> str | None:
    """``"kill_fraction=0.2 kill_step=50"``: the options eval.json's ``perturbation`` records (None: none)."""
    p = (ev or {}).get("perturbation")
    if not isinstance(p, dict):
        return None
    return " ".join(f"{k}={fmt(v)}" for k, v in p.items() if k not in _NOT_OPTIONS) or None


def _mean(values: Sequence[float]) -> float | None:
    return float(np.mean(values)) if values else None


def run_rows(run: Run) -> list[dict[str, Any]]:
    """One row per N of a run evaluated under a perturbation (the module docstring); ``[]`` otherwise."""
    label = perturbation_label(run.eval)
    if run.eval is None or label is None:
        return []
    metric = run.eval["perturbation"].get("main_metric")
    by_n: dict[str, list[dict[str, Any]]] = {}
    for r in run.eval.get("results", []):
        by_n.setdefault(str(r["n_agents"]), []).append(r)
    rows = []
    for n, entries in sorted(by_n.items(), key=lambda kv: agg.n_key(kv[0])):
        res = [e["resilience"] for e in entries if isinstance(e.get("resilience"), dict)]
        back = [x["reconvergence_steps"] for x in res if x.get("reconvergence_steps") is not None]
        quality = [x["quality_after"] for x in res if agg.is_number(x.get("quality_after"))]
        final = [e[metric] for e in entries if isinstance(metric, str) and agg.is_number(e.get(metric))]
        rows.append(
            {
                "seed": run.seed,
                "n_agents": n,
                "perturbation": label,
                "metric": metric if isinstance(metric, str) else (res[0].get("metric") if res else None),
                "step": run.eval["perturbation"].get("step"),
                "layouts": len(entries),
                "reconverged": len(back) if res else None,
                "reconvergence_steps": _mean(back),
                "quality_after": _mean(quality),
                "final": _mean(final),
            }
        )
    return rows


def _stats(values: Sequence[float | None]) -> dict[str, float]:
    return agg.stats([v for v in values if v is not None])


def compute(groups: Sequence[agg.Group], root: Path) -> dict[str, list[dict[str, Any]]]:
    """report.json's ``resilience``: ``{"runs": [per run and N], "groups": [per group, perturbation and N]}``."""
    runs: list[dict[str, Any]] = []
    summary: list[dict[str, Any]] = []
    for g in groups:
        cells: dict[tuple[str, str], list[dict[str, Any]]] = {}
        for run in g.runs:
            for row in run_rows(run):
                row = {"group": g.label, "run": rel(run.path, root), **row}
                runs.append(row)
                cells.setdefault((row["perturbation"], row["n_agents"]), []).append(row)
        for (label, n), rows in cells.items():
            shares = [r["reconverged"] / r["layouts"] for r in rows if r["reconverged"] is not None and r["layouts"]]
            summary.append(
                {
                    "group": g.label,
                    "perturbation": label,
                    "n_agents": n,
                    "metric": rows[0]["metric"],
                    "seeds": [r["seed"] for r in rows],
                    "reconverged_share": agg.stats(shares),
                    "reconvergence_steps": _stats([r["reconvergence_steps"] for r in rows]),
                    "quality_after": _stats([r["quality_after"] for r in rows]),
                    "final": _stats([r["final"] for r in rows]),
                }
            )
    return {"runs": runs, "groups": summary}


def _pm(s: dict[str, float]) -> str:
    return "—" if not s["n"] else f"{fmt(s['mean'])} ± {fmt(s['std'])} (n={s['n']})"


def _opt(v: Any) -> str:
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else fmt(v)


def section(data: dict[str, list[dict[str, Any]]], out: OutputDir) -> list[str]:
    """The section's lines (none when no evaluated run was perturbed); its figures are written as it goes."""
    if not data["runs"]:
        return []
    md = [
        TITLE,
        "",
        "From each run's eval/eval.json written under a perturbation (scarlib-eval kill_fraction / add_agents / "
        "message_loss / clock_jitter). Re-convergence: steps after the perturbation until the task's main metric "
        "stays within 10% of the same policy's on the same layouts without it (mean over the evaluation layouts that "
        "re-converged); quality: the metric at the end over the unperturbed one's (1: as if nothing happened); "
        "final: the metric at the end. Per group: "
        "mean ± std over training seeds (n: the seeds that have the number).",
        "",
    ]
    rows = [
        [
            s["group"],
            s["perturbation"],
            s["n_agents"],
            s["metric"] or "—",
            ", ".join(str(x) for x in s["seeds"]),
            _pm(s["reconverged_share"]),
            _pm(s["reconvergence_steps"]),
            _pm(s["quality_after"]),
            _pm(s["final"]),
        ]
        for s in data["groups"]
    ]
    header = ["group", "perturbation", "N", "metric", "seeds", "re-converged share", "re-convergence steps"]
    md += table([*header, "quality after", "final"], rows)
    md += ["Per training seed:", ""]
    per_run = [
        [
            r["group"],
            r["run"],
            r["seed"],
            r["perturbation"],
            r["n_agents"],
            "—" if r["reconverged"] is None else f"{r['reconverged']}/{r['layouts']}",
            _opt(r["reconvergence_steps"]),
            _opt(r["quality_after"]),
            _opt(r["final"]),
        ]
        for r in data["runs"]
    ]
    header = ["group", "run", "seed", "perturbation", "N", "re-converged", "re-convergence steps"]
    md += table([*header, "quality after", "final"], per_run)
    for n in sorted({s["n_agents"] for s in data["groups"]}, key=agg.n_key):
        cells = [s for s in data["groups"] if s["n_agents"] == n]
        values = {
            f"{s['group']} | {s['perturbation']}": {
                key: [r[key] for r in data["runs"] if _same(r, s)]
                for key in ("reconvergence_steps", "quality_after", "final")
            }
            for s in cells
        }
        png = plot_resilience(values, out.figure(f"resilience_n{slug(n)}.png"), f"N = {n}: per training seed")
        md += [f"![resilience at N = {n}]({rel(png, out.root)})", ""]
    return md


def _same(row: dict[str, Any], cell: dict[str, Any]) -> bool:
    return all(row[k] == cell[k] for k in ("group", "perturbation", "n_agents"))
