"""Build ``report.md`` (+ its PNGs), ``report.json`` and ``marl_eval.json`` for a set of runs.

Three steps, each its own function: :func:`collect_groups` (the runs, grouped, each seed once),
:func:`aggregate` (report.json's numbers, :mod:`scarlib.report.tables`) and :func:`write_markdown` (the
sections, :mod:`scarlib.report.sections` and :mod:`scarlib.report.iqm`); :func:`build_report` runs them and
writes the files. Every file written goes through :class:`~scarlib.report.safety.OutputDir` (nothing lands
outside the output directory), every figure name through :func:`~scarlib.report.safety.slug`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scarlib.report import aggregate as agg
from scarlib.report import iqm, resilience, sections, tables
from scarlib.report.collect import Collection, Run, collect
from scarlib.report.markdown import fmt
from scarlib.report.marl_eval import to_marl_eval
from scarlib.report.safety import OutputDir

#: Which way is better, for the metrics that have one (+1: higher, -1: lower); the others (distances whose
#: target is near δ) get an IQM but no probability of improvement or performance profile.
#: Better directions every evaluation has; each run's eval.json adds its task's (``metric_directions``).
BASE_DIRECTIONS = {"return": 1, "reward_mean": 1}
#: The score of the performance profiles: the first of these that every group of a task has.
PROFILE_METRICS = iqm.PROFILE_METRICS
#: The files :func:`build_report` writes into its output directory (and ``report_figures/``).
OUTPUT_FILES = ("report.md", "report.json", "marl_eval.json")

__all__ = ["build_report", "collect_groups", "aggregate", "write_markdown", "fmt", "left_out", "skipped_files"]

left_out = tables.left_out
skipped_files = tables.skipped_files
cpu_model = tables.cpu_model


@dataclass
class Collected:
    """The runs of a report: what was found, the groups (each seed once), the runs they hold, the duplicates."""

    root: Path
    found: Collection
    groups: list[agg.Group]
    runs: list[Run]
    duplicates: list[agg.DuplicateSeed]


def collect_groups(path: str | Path) -> Collected:
    """Collect the runs under ``path`` and group the finished ones; a seed repeated within a group is counted
    once (:func:`scarlib.report.aggregate.dedupe_seeds`)."""
    root = Path(path)
    found = collect(root)
    groups = agg.group_runs(found.finished)
    duplicates = agg.dedupe_seeds(groups)
    dropped = {id(r) for d in duplicates for r in d.dropped}
    runs = [r for r in found.finished if id(r) not in dropped]
    return Collected(root, found, groups, runs, duplicates)


def aggregate(c: Collected) -> dict[str, Any]:
    """report.json's numbers, but the rliable ones (:func:`scarlib.report.iqm.section` adds those)."""
    return {
        "path": str(c.root),
        "groups": [tables.group_data(g) for g in c.groups],
        "left_out": tables.left_out(c.found),
        "skipped_files": tables.skipped_files(c.found),
        "duplicate_seeds": tables.duplicate_seeds(c.duplicates, c.root),
        "resilience": resilience.compute(c.groups, c.root),
    }


def write_markdown(c: Collected, data: dict[str, Any], out: OutputDir) -> list[str]:
    """The lines of report.md (figures written as it goes); adds the rliable numbers, the environment and
    marl_eval.json's notes to ``data``."""
    md = sections.header(c.root.resolve().name, len(c.runs), len(c.groups), data)
    md += sections.left_out_section(data["left_out"]) + sections.skipped_section(data["skipped_files"])
    md += sections.duplicates_section(data["duplicate_seeds"])
    md += sections.groups_section(c.groups, c.root) + sections.configuration_section(c.runs, c.root)
    md += sections.curves_section(tables.curves_by_column(c.groups, c.runs), out)
    md += sections.evaluation_section(c.groups, data["groups"], out)
    md += resilience.section(data["resilience"], out)
    md += iqm.section(c.groups, tables.directions(c.groups, BASE_DIRECTIONS), data, out)
    md += sections.timings_section(data["groups"])
    env_rows = tables.environment(c.runs)
    data["environment"] = dict(env_rows)
    md += sections.environment_section(env_rows) + sections.commands_section(c.runs, c.root)
    return md


def build_report(path: str | Path, out_dir: str | Path | None = None) -> dict[str, Any]:
    """Collect the runs under ``path``, write the report files into ``out_dir`` (default ``path``).

    Only finished runs are aggregated, each seed of a group once. Failed and unfinished runs are listed
    (``left_out``) with their status, runs repeating a seed of their group (``duplicate_seeds``), and every
    file that could not be read is named with the reason (``skipped_files``), in report.md and in the
    returned (and written) report.json. Raises :class:`~scarlib.report.safety.UnsafePath` (a ``ValueError``)
    before writing a file that would land outside ``out_dir``."""
    c = collect_groups(path)
    out = OutputDir(Path(out_dir) if out_dir is not None else c.root)
    targets = [out.file(name) for name in OUTPUT_FILES]
    out.figure("")  # the figures' folder, checked before anything is written
    data = aggregate(c)
    md = write_markdown(c, data, out)
    marl, notes = to_marl_eval(c.groups)
    data["marl_eval_notes"] = notes
    md += sections.files_section(notes)
    out.root.mkdir(parents=True, exist_ok=True)
    for target, text in zip(targets, ("\n".join(md), _json(data), _json(marl)), strict=True):
        target.write_text(text)
    return data


def _json(obj: Any) -> str:
    return json.dumps(_clean(obj), indent=1, allow_nan=False)


def _clean(obj: Any) -> Any:
    """NaN/inf → None so the JSON is strict."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
