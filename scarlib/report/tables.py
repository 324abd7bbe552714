"""The numbers of a report (report.json's content) from the collected runs and their groups; no Markdown, no
figures (:mod:`scarlib.report.sections` writes those)."""

from __future__ import annotations

import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from scarlib.report import aggregate as agg
from scarlib.report.collect import Collection, Run
from scarlib.report.markdown import fmt, metric_order, rel

#: Package versions listed in the Environment section (from each run's summary.json).
VERSION_KEYS = ("python", "torch", "torchrl", "tensordict", "hydra", "scarlib")
#: The timings.csv totals of the Wall time section, in its column order.
TIMING_KEYS = ("wall_s", "collect_s", "train_s", "eval_s", "agent_steps_per_s")

Curve = tuple[Any, Any, Any]


def cpu_model() -> str:
    """This machine's CPU model (``/proc/cpuinfo``, else :mod:`platform`)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def left_out(found: Collection) -> list[dict[str, str]]:
    """The runs not aggregated (failed, unfinished, unreadable): ``[{"run", "status", "reason"}]``."""
    out = [{"run": rel(r.path, found.root), "status": r.status, "reason": r.status_reason} for r in found.not_finished]
    out += [
        {"run": rel(p, found.root), "status": "unreadable", "reason": f"{reason} (its configuration is unknown)"}
        for p, reason in found.unreadable
    ]
    return sorted(out, key=lambda e: e["run"])


def skipped_files(found: Collection) -> list[dict[str, str]]:
    """The files that could not be used: ``[{"file", "reason"}]``."""
    return [{"file": rel(s.path, found.root), "reason": s.reason} for s in found.skipped]


def duplicate_seeds(duplicates: Sequence[agg.DuplicateSeed], root: Path) -> list[dict[str, Any]]:
    """The runs left out for a seed already in their group: ``[{"group", "seed", "kept", "left_out"}]``."""
    return [
        {
            "group": d.group,
            "seed": d.seed,
            "kept": rel(d.kept.path, root),
            "left_out": [rel(r.path, root) for r in d.dropped],
        }
        for d in duplicates
    ]


def group_curves(group: agg.Group) -> dict[str, Curve]:
    """``{column: (iterations, mean, std)}``: the group's learning curves over seeds."""
    curves = {col: agg.learning_curve(group, col) for col in agg.curve_columns(group.runs)}
    return {col: c for col, c in curves.items() if c is not None}


def curves_by_column(groups: Sequence[agg.Group], runs: Sequence[Run]) -> dict[str, dict[str, Curve]]:
    """``{column: {group label: (iterations, mean, std)}}`` for every reward column of ``runs``."""
    out: dict[str, dict[str, Curve]] = {}
    for col in agg.curve_columns(runs):
        curves = {g.label: c for g in groups if (c := agg.learning_curve(g, col)) is not None}
        if curves:
            out[col] = curves
    return out


def group_data(group: agg.Group) -> dict[str, Any]:
    """One group's entry of report.json: what it is, its runs, evaluation statistics, timings and curves."""
    table, sources = agg.eval_table(group)
    return {
        "label": group.label,
        "identity": list(group.identity),
        "extra": group.extra,
        "seeds": group.seeds,
        "runs": [str(r.path) for r in group.runs],
        "eval": table,
        "eval_sources": sources,
        "timings": agg.timing_stats(group),
        "curves": {
            col: {"iteration": c[0].tolist(), "mean": c[1].tolist(), "std": c[2].tolist()}
            for col, c in group_curves(group).items()
        },
    }


def baseline_rows(runs: Sequence[Run]) -> tuple[list[str], list[list[Any]]]:
    """``(columns, rows)``: each baseline's final metrics per N (the mean over runs of each run's mean over eval
    seeds); the columns are the metrics the evaluations list (the task's, in its order)."""
    columns = metric_order([str(m) for r in runs for m in (r.eval or {}).get("metrics", []) if m != "return"])
    acc: dict[tuple[str, str], dict[str, list[float]]] = {}
    for r in runs:
        for name, b in ((r.eval or {}).get("baselines") or {}).items():
            for n, s in b.get("summary", {}).items():
                for k in columns:
                    v = s.get(k) if isinstance(s, dict) else None
                    if isinstance(v, dict) and agg.is_number(v.get("mean")):
                        acc.setdefault((name, n), {}).setdefault(k, []).append(v["mean"])
    rows = []
    for (name, n), m in sorted(acc.items(), key=lambda kv: (kv[0][0], agg.n_key(kv[0][1]))):
        rows.append([name, n, *(fmt(agg.stats(m[k])["mean"]) if k in m else "—" for k in columns)])
    return columns, rows


def environment(runs: Sequence[Run]) -> list[list[str]]:
    """``[[item, value]]``: the package versions and git commits the runs recorded, and this machine."""
    rows = []
    versions = [v if isinstance(v := r.summary.get("versions"), dict) else {} for r in runs]
    for key in VERSION_KEYS:
        rows.append([key, ", ".join(sorted({str(v.get(key, "?")) for v in versions}))])
    rows.append(["git commit", ", ".join(sorted({str(r.summary.get("git_commit", "?")) for r in runs}))])
    rows.append(["CPU (this machine)", cpu_model()])
    rows.append(["platform (this machine)", platform.platform()])
    return rows


def directions(groups: Sequence[agg.Group], base: dict[str, int]) -> dict[str, int]:
    """Metric → +1 (higher is better) / -1 (lower): ``base``, then what the runs' summary.json and eval.json
    say (the task's ``metric_directions``); metrics with no better side are left out."""
    out = dict(base)
    for g in groups:
        for r in g.runs:
            for source in (r.summary, r.eval or {}):
                given = source.get("metric_directions") or {}
                out.update({str(m): int(d) for m, d in given.items() if d in (-1, 1)})
    return out
