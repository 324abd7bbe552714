"""The Markdown sections of report.md (all but the rliable one, :mod:`scarlib.report.iqm`), each from the
numbers :mod:`scarlib.report.tables` computed; the figures they show are written through an
:class:`~scarlib.report.safety.OutputDir`."""

from __future__ import annotations

import math
import os
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from scarlib.report import aggregate as agg
from scarlib.report import tables
from scarlib.report.collect import Run
from scarlib.report.markdown import as_found, fmt, rel, table
from scarlib.report.plots import plot_learning_curve
from scarlib.report.safety import OutputDir, is_inside, slug

INTRO = (
    "{runs} finished run(s) in {groups} group(s), grouped by (task, algorithm, mode, "
    "observation) and any other setting that varies, across seeds. Statistics over seeds: mean ± sample "
    "std (ddof=1); 95% CI = mean ± t(0.975, n−1)·std/√n; and, with rliable, the interquartile mean (IQM) "
    "with 95% stratified-bootstrap CIs, probabilities of improvement and performance profiles "
    "(section *Interquartile mean, probability of improvement, performance profiles*)."
)
FILES = (
    "`report.json` (the numbers above); `marl_eval.json`: marl-eval's raw-data layout (as BenchMARL writes "
    'it): `{"scarlib": {task: {algorithm: {"seed_<s>": {"step_<i>": {"step_count", metric: [...]}, '
    '"absolute_metrics": {metric: [...]}}}}}}`; each step is one periodic evaluation (its mean over the '
    "evaluation episodes), `absolute_metrics` the final policy's per-episode values (eval/eval.json at the "
    "training N, else the last periodic evaluation), every step under the same metric names."
)


def header(title: str, runs: int, groups: int, data: dict[str, Any]) -> list[str]:
    """The title, what the statistics are, and how many runs/files were left out."""
    md = [f"# scarlib report — {title}", "", INTRO.format(runs=runs, groups=groups), ""]
    if data["left_out"] or data["skipped_files"]:
        md += [
            f"**{len(data['left_out'])} run(s) left out** (failed, unfinished or unreadable) and "
            f"**{len(data['skipped_files'])} file(s) skipped**: see below.",
            "",
        ]
    if data["duplicate_seeds"]:
        dropped = sum(len(d["left_out"]) for d in data["duplicate_seeds"])
        md += [f"**{dropped} run(s) repeat a seed of their group** and are not counted: see *Duplicate seeds*.", ""]
    return md


def left_out_section(entries: Sequence[dict[str, str]]) -> list[str]:
    """The runs that are not aggregated, with their status."""
    md = ["## Runs left out (failed, unfinished or unreadable)", ""]
    if not entries:
        return md + ["None: every run found finished.", ""]
    md += [
        "A run is finished when summary.json is there and its newest checkpoint is at "
        "trainer.iterations; only finished runs are in the groups and statistics below.",
        "",
    ]
    return md + table(["run", "status", "reason"], [[e["run"], e["status"], e["reason"]] for e in entries])


def skipped_section(entries: Sequence[dict[str, str]]) -> list[str]:
    """The files that could not be used, and why."""
    md = ["## Files skipped", ""]
    if not entries:
        return md + ["None: every file was read.", ""]
    return md + table(["file", "why"], [[e["file"], e["reason"]] for e in entries])


def duplicates_section(entries: Sequence[dict[str, Any]]) -> list[str]:
    """The runs not counted because their group has their seed already (only when there are any)."""
    if not entries:
        return []
    md = [
        "## Duplicate seeds",
        "",
        "Runs of one group with the same seed are copies of one experiment, not independent samples: every "
        "statistic below counts each seed once, from the first of its runs by path (kept); the others are "
        "left out of the groups, statistics, figures and marl_eval.json.",
        "",
    ]
    rows = [[e["group"], e["seed"], e["kept"], "<br>".join(e["left_out"])] for e in entries]
    return md + table(["group", "seed", "kept", "left out"], rows)


def groups_section(groups: Sequence[agg.Group], root: Path) -> list[str]:
    """One row per group: its seeds and runs."""
    rows = [
        [g.label, ", ".join(str(s) for s in g.seeds), "<br>".join(rel(r.path, root) for r in g.runs)] for g in groups
    ]
    return ["## Groups", ""] + table(["group", "seeds", "runs"], rows)


def configuration_section(runs: Sequence[Run], root: Path) -> list[str]:
    """What varies across runs (per run) and what is fixed."""
    varying, fixed = agg.config_table(runs)
    md = ["## Configuration", "", "### What varies across runs", ""]
    if varying:
        keys = list(varying)
        rows = [[rel(r.path, root), *(fmt(varying[k][i]) for k in keys)] for i, r in enumerate(runs)]
        md += table(["run", *keys], rows)
    else:
        md += ["Nothing: a single configuration.", ""]
    return md + ["### What is fixed", ""] + table(["key", "value"], [[k, fmt(v)] for k, v in fixed.items()])


def curves_section(curves: dict[str, dict[str, tables.Curve]], out: OutputDir) -> list[str]:
    """One figure per reward column (``report_figures/curve_<column>.png``) and its final values per group."""
    md = ["## Learning curves (mean ± std over seeds)", ""]
    for col, by_group in curves.items():
        png = plot_learning_curve(by_group, col, out.figure(f"curve_{slug(col)}.png"))
        md += [f"![{col}]({rel(png, out.root)})", ""]
        rows = [[label, fmt(float(c[1][-1])), fmt(float(c[2][-1])), int(c[0][-1])] for label, c in by_group.items()]
        md += [f"Final `{col}`:", ""] + table(["group", "mean", "std", "iteration"], rows)
    return md


def _eval_tables(evals: dict[str, dict[str, dict[str, float]]]) -> list[str]:
    md = []
    for n, metrics in evals.items():
        rows = []
        for k, s in metrics.items():  # the order the evaluation wrote them in: the task's own
            ci = "—" if math.isnan(s["ci95"]) else f"[{fmt(s['mean'] - s['ci95'])}, {fmt(s['mean'] + s['ci95'])}]"
            rows.append([k, f"{fmt(s['mean'])} ± {fmt(s['std'])}", ci, s["n"]])
        md += [f"N = {n}:", ""] + table(["metric", "mean ± std", "95% CI", "seeds"], rows)
    return md


def _eval_plots(runs: Sequence[Run], out: OutputDir) -> list[str]:
    """Links to the first evaluated run's own plots (those inside its run directory)."""
    first = next((r for r in runs if r.eval), None)
    if first is None or first.eval is None:
        return []
    plots = first.eval.get("plots", [])
    md = []
    for p in plots if isinstance(plots, list) else []:
        if isinstance(p, str) and (first.path / p).is_file() and is_inside(first.path / p, first.path):
            md += [f"![{p} (seed {first.seed})]({os.path.relpath(first.path / p, out.root)})", ""]
    return md


def evaluation_section(groups: Sequence[agg.Group], data: Sequence[dict[str, Any]], out: OutputDir) -> list[str]:
    """Per group: the evaluation statistics over seeds per N, its baselines, its evaluation plots."""
    md = ["## Evaluation", ""]
    for g, gdata in zip(groups, data, strict=True):
        md += [f"### {g.label}", "", f"Source per run: {', '.join(sorted(set(gdata['eval_sources'])))}.", ""]
        if not gdata["eval"]:
            md += ["No evaluation data.", ""]
        md += _eval_tables(gdata["eval"])
        base_columns, base_rows = tables.baseline_rows(g.runs)
        if base_rows:
            md += ["Baselines (eval/eval.json, mean over runs of each run's mean over eval seeds):", ""]
            md += table(["baseline", "N", *base_columns], base_rows)
        md += _eval_plots(g.runs, out)
    return md


def timings_section(data: Sequence[dict[str, Any]]) -> list[str]:
    """Per group: total seconds and throughput (mean ± std over seeds)."""
    md = ["## Wall time and throughput", "", "From timings.csv (per run: total seconds, mean agent-steps/s).", ""]
    rows = []
    for gdata in data:
        t = gdata["timings"]
        cells = (f"{fmt(t[k]['mean'])} ± {fmt(t[k]['std'])}" if k in t else "—" for k in tables.TIMING_KEYS)
        rows.append([gdata["label"], *cells])
    return md + table(["group", *tables.TIMING_KEYS], rows)


def environment_section(rows: Sequence[Sequence[str]]) -> list[str]:
    """Versions, commits and this machine."""
    return ["## Environment", ""] + table(["item", "value"], rows)


def commands_section(runs: Sequence[Run], root: Path) -> list[str]:
    """The training and evaluation commands of every run, and this report's."""
    md = ["## Commands that regenerate every number", "", "```sh"]
    for r in runs:
        cmd = r.summary.get("command")
        if cmd:
            md.append(f"{cmd}  # -> {rel(r.path, root)}")
        if r.eval and r.eval.get("command"):
            md.append(as_found(str(r.eval["command"]), r.path))
    md.append(f"scarlib-report path={shlex.quote(str(root))}")
    return md + ["```", ""]


def files_section(notes: Sequence[str]) -> list[str]:
    """What report.json and marl_eval.json hold, and what marl_eval.json left out."""
    md = ["## Files", "", FILES, ""]
    if notes:
        md += ["To keep marl_eval.json consistent (marl-eval's `DiagnoseData` checks):", ""]
        md += [f"- {n}" for n in notes] + [""]
    return md
