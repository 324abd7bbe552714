"""Build ``report.md`` (+ its PNGs), ``report.json`` and ``marl_eval.json`` for a set of runs."""

from __future__ import annotations

import json
import math
import os
import platform
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from scarlib.report import aggregate as agg
from scarlib.report import stats
from scarlib.report.collect import Collection, Run, collect
from scarlib.report.marl_eval import to_marl_eval
from scarlib.report.plots import (
    plot_interval_estimates,
    plot_learning_curve,
    plot_performance_profile,
    plot_probability_of_improvement,
)

#: Which way is better, for the metrics that have one (+1: higher, -1: lower); the others (distances whose
#: target is near δ) get an IQM but no probability of improvement or performance profile.
#: Better directions every evaluation has; each run's eval.json adds its task's (``metric_directions``).
BASE_DIRECTIONS = {"return": 1, "reward_mean": 1}
#: The score of the performance profiles: the first of these that every group of a task has.
PROFILE_METRICS = ("return", "reward_mean")


def fmt(x: Any) -> str:
    if isinstance(x, float):
        return "nan" if math.isnan(x) else f"{x:.6g}"
    return str(x)


def _cell(v: Any) -> str:
    return str(v).replace("|", "\\|").replace("\n", " ")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def _rel(path: Path, root: Path) -> str:
    try:
        rel = str(path.resolve().relative_to(root.resolve()))
        return rel if rel != "." else path.name
    except ValueError:
        return str(path)


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    lines = ["| " + " | ".join(_cell(h) for h in header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_cell(c) for c in row) + " |" for row in rows]
    return lines + [""]


def left_out(found: Collection) -> list[dict[str, str]]:
    """The runs not aggregated (failed, unfinished, unreadable): ``[{"run", "status", "reason"}]``."""
    out = [{"run": _rel(r.path, found.root), "status": r.status, "reason": r.status_reason} for r in found.not_finished]
    out += [
        {"run": _rel(p, found.root), "status": "unreadable", "reason": f"{reason} (its configuration is unknown)"}
        for p, reason in found.unreadable
    ]
    return sorted(out, key=lambda e: e["run"])


def skipped_files(found: Collection) -> list[dict[str, str]]:
    """The files that could not be used: ``[{"file", "reason"}]``."""
    return [{"file": _rel(s.path, found.root), "reason": s.reason} for s in found.skipped]


def build_report(path: str | Path, out_dir: str | Path | None = None) -> dict[str, Any]:
    """Collect the runs under ``path``, write the report files into ``out_dir`` (default ``path``).

    Only finished runs are aggregated. Failed and unfinished runs are listed (``left_out``) with their status,
    and every file that could not be read is named with the reason (``skipped_files``), in report.md and in
    the returned (and written) report.json."""
    root = Path(path)
    found = collect(root)
    runs = found.finished
    out = Path(out_dir) if out_dir is not None else root
    out.mkdir(parents=True, exist_ok=True)
    fig_dir = out / "report_figures"
    groups = agg.group_runs(runs)
    varying, fixed = agg.config_table(runs)
    data: dict[str, Any] = {
        "path": str(root),
        "groups": [],
        "left_out": left_out(found),
        "skipped_files": skipped_files(found),
    }
    md: list[str] = [f"# scarlib report — {root.resolve().name}", ""]
    md += [
        f"{len(runs)} finished run(s) in {len(groups)} group(s), grouped by (task, algorithm, mode, "
        "observation) and any other setting that varies, across seeds. Statistics over seeds: mean ± sample "
        "std (ddof=1); 95% CI = mean ± t(0.975, n−1)·std/√n; and, with rliable, the interquartile mean (IQM) "
        "with 95% stratified-bootstrap CIs, probabilities of improvement and performance profiles "
        "(section *Interquartile mean, probability of improvement, performance profiles*).",
        "",
    ]
    if data["left_out"] or data["skipped_files"]:
        md += [
            f"**{len(data['left_out'])} run(s) left out** (failed, unfinished or unreadable) and "
            f"**{len(data['skipped_files'])} file(s) skipped**: see below.",
            "",
        ]
    md += ["## Runs left out (failed, unfinished or unreadable)", ""]
    if data["left_out"]:
        md += [
            "A run is finished when summary.json is there and its newest checkpoint is at "
            "trainer.iterations; only finished runs are in the groups and statistics below.",
            "",
        ]
        md += _table(["run", "status", "reason"], [[e["run"], e["status"], e["reason"]] for e in data["left_out"]])
    else:
        md += ["None: every run found finished.", ""]
    md += ["## Files skipped", ""]
    if data["skipped_files"]:
        md += _table(["file", "why"], [[e["file"], e["reason"]] for e in data["skipped_files"]])
    else:
        md += ["None: every file was read.", ""]

    md += ["## Groups", ""]
    md += _table(
        ["group", "seeds", "runs"],
        [
            [g.label, ", ".join(str(s) for s in g.seeds), "<br>".join(_rel(r.path, root) for r in g.runs)]
            for g in groups
        ],
    )

    md += ["## Configuration", "", "### What varies across runs", ""]
    if varying:
        keys = list(varying)
        md += _table(
            ["run", *keys],
            [[_rel(r.path, root), *(fmt(varying[k][i]) for k in keys)] for i, r in enumerate(runs)],
        )
    else:
        md += ["Nothing: a single configuration.", ""]
    md += ["### What is fixed", ""]
    md += _table(["key", "value"], [[k, fmt(v)] for k, v in fixed.items()])

    md += ["## Learning curves (mean ± std over seeds)", ""]
    for col in agg.curve_columns(runs):
        curves = {g.label: c for g in groups if (c := agg.learning_curve(g, col)) is not None}
        if not curves:
            continue
        png = plot_learning_curve(curves, col, fig_dir / f"curve_{col}.png")
        md += [f"![{col}]({_rel(png, out)})", ""]
        rows = [[label, fmt(float(c[1][-1])), fmt(float(c[2][-1])), int(c[0][-1])] for label, c in curves.items()]
        md += [f"Final `{col}`:", ""] + _table(["group", "mean", "std", "iteration"], rows)

    md += ["## Evaluation", ""]
    for g in groups:
        table, sources = agg.eval_table(g)
        gdata: dict[str, Any] = {
            "label": g.label,
            "identity": list(g.identity),
            "extra": g.extra,
            "seeds": g.seeds,
            "runs": [str(r.path) for r in g.runs],
            "eval": table,
            "eval_sources": sources,
            "timings": agg.timing_stats(g),
            "curves": {},
        }
        for col in agg.curve_columns(g.runs):
            c = agg.learning_curve(g, col)
            if c is not None:
                gdata["curves"][col] = {
                    "iteration": c[0].tolist(),
                    "mean": c[1].tolist(),
                    "std": c[2].tolist(),
                }
        data["groups"].append(gdata)
        md += [f"### {g.label}", "", f"Source per run: {', '.join(sorted(set(sources)))}.", ""]
        if not table:
            md += ["No evaluation data.", ""]
        for n, metrics in table.items():
            rows = []
            for k in metrics:  # the order the evaluation wrote them in: the task's own
                s = metrics[k]
                ci = "—" if math.isnan(s["ci95"]) else f"[{fmt(s['mean'] - s['ci95'])}, {fmt(s['mean'] + s['ci95'])}]"
                rows.append([k, f"{fmt(s['mean'])} ± {fmt(s['std'])}", ci, s["n"]])
            md += [f"N = {n}:", ""] + _table(["metric", "mean ± std", "95% CI", "seeds"], rows)
        base_columns, base_rows = _baseline_rows(g.runs)
        if base_rows:
            md += ["Baselines (eval/eval.json, mean over runs of each run's mean over eval seeds):", ""]
            md += _table(["baseline", "N", *base_columns], base_rows)
        first = next((r for r in g.runs if r.eval), None)
        plots = first.eval.get("plots", []) if first and first.eval else []
        for p in plots if isinstance(plots, list) else []:
            assert first is not None  # the plots are its eval's
            if isinstance(p, str) and (first.path / p).is_file():
                md += [f"![{p} (seed {first.seed})]({os.path.relpath(first.path / p, out)})", ""]

    md += _rliable_section(groups, data, out, fig_dir)

    md += [
        "## Wall time and throughput",
        "",
        "From timings.csv (per run: total seconds, mean agent-steps/s).",
        "",
    ]
    rows = []
    for g in groups:
        t = agg.timing_stats(g)
        rows.append(
            [
                g.label,
                *(
                    f"{fmt(t[k]['mean'])} ± {fmt(t[k]['std'])}" if k in t else "—"
                    for k in ("wall_s", "collect_s", "train_s", "eval_s", "agent_steps_per_s")
                ),
            ]
        )
    md += _table(["group", "wall_s", "collect_s", "train_s", "eval_s", "agent_steps_per_s"], rows)

    md += ["## Environment", ""]
    env_rows = []
    versions = [v if isinstance(v := r.summary.get("versions"), dict) else {} for r in runs]
    for key in ("python", "torch", "torchrl", "tensordict", "hydra", "scarlib"):
        vals = sorted({str(v.get(key, "?")) for v in versions})
        env_rows.append([key, ", ".join(vals)])
    env_rows.append(["git commit", ", ".join(sorted({str(r.summary.get("git_commit", "?")) for r in runs}))])
    env_rows.append(["CPU (this machine)", cpu_model()])
    env_rows.append(["platform (this machine)", platform.platform()])
    md += _table(["item", "value"], env_rows)
    data["environment"] = dict(env_rows)

    md += ["## Commands that regenerate every number", "", "```sh"]
    for r in runs:
        cmd = r.summary.get("command")
        if cmd:
            md.append(f"{cmd}  # -> {_rel(r.path, root)}")
        if r.eval and r.eval.get("command"):
            md.append(_as_found(str(r.eval["command"]), r.path))
    md.append(f"scarlib-report path={shlex.quote(str(root))}")
    md += ["```", ""]
    marl, notes = to_marl_eval(groups)
    data["marl_eval_notes"] = notes
    md += [
        "## Files",
        "",
        "`report.json` (the numbers above); `marl_eval.json`: marl-eval's raw-data layout (as BenchMARL writes "
        'it): `{"scarlib": {task: {algorithm: {"seed_<s>": {"step_<i>": {"step_count", metric: [...]}, '
        '"absolute_metrics": {metric: [...]}}}}}}`; each step is one periodic evaluation (its mean over the '
        "evaluation episodes), `absolute_metrics` the final policy's per-episode values (eval/eval.json at the "
        "training N, else the last periodic evaluation), every step under the same metric names.",
        "",
    ]
    if notes:
        md += ["To keep marl_eval.json consistent (marl-eval's `DiagnoseData` checks):", ""]
        md += [f"- {n}" for n in notes] + [""]

    (out / "report.md").write_text("\n".join(md))
    (out / "report.json").write_text(json.dumps(_clean(data), indent=1, allow_nan=False))
    (out / "marl_eval.json").write_text(json.dumps(_clean(marl), indent=1, allow_nan=False))
    return data


def _as_found(command: str, run_path: Path) -> str:
    """``command`` with its ``run_dir=`` written as the report found the run (scarlib-eval records the
    absolute path: a report made from a relative ``path=`` then names no machine's folders)."""
    try:
        words = shlex.split(command)
    except ValueError:
        return command
    out = []
    for w in words:
        if w.startswith("run_dir="):
            given = Path(w[len("run_dir=") :])
            try:
                if given.resolve() == run_path.resolve():
                    w = f"run_dir={run_path}"
            except OSError:
                pass
        out.append(w)
    return shlex.join(out)


def _ci(lo: float, hi: float) -> str:
    return f"[{fmt(lo)}, {fmt(hi)}]"


def _metric_order(metrics: Sequence[str]) -> list[str]:
    """``metrics`` once each, in the order first seen (the evaluations' own order)."""
    return list(dict.fromkeys(metrics))


def _directions(groups: Sequence[agg.Group]) -> dict[str, int]:
    """Metric → +1 (higher is better) / -1 (lower), from the runs' eval.json; metrics with no better side left out."""
    out = dict(BASE_DIRECTIONS)
    for g in groups:
        for r in g.runs:
            for source in (r.summary, r.eval or {}):  # the task's, as the trainer and scarlib-eval wrote them
                given = source.get("metric_directions") or {}
                out.update({str(m): int(d) for m, d in given.items() if d in (-1, 1)})
    return out


def _slug(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in text)


def _rliable_section(groups: Sequence[agg.Group], data: dict[str, Any], out: Path, fig_dir: Path) -> list[str]:
    """IQM with stratified-bootstrap CIs per group and metric, probability of improvement between the
    groups of a task, performance profiles (rliable); figures under ``fig_dir``; numbers into ``data``."""
    directions = _directions(groups)
    md = ["## Interquartile mean, probability of improvement, performance profiles", ""]
    ok, why = stats.available()
    data["rliable"] = {"available": ok}
    if not ok:
        data["rliable"]["reason"] = why
        return md + [
            f"Not computed: rliable does not import here ({why}). Install it with "
            "`pip install 'rliable>=1.2' 'pandas<3'` and run scarlib-report again.",
            "",
        ]
    md += [
        "Scores: each run's final evaluation, one score per seed (the values of the Evaluation tables: "
        "eval/eval.json's mean over its evaluation episodes, else the last periodic evaluation); each group is "
        "one task. Computed with rliable (Agarwal et al., NeurIPS 2021): IQM = `rliable.metrics.aggregate_iqm` "
        "(25% trimmed mean: floor(n/4) scores cut from each end; with 3 seeds none is cut, so the IQM is the "
        f"mean); 95% CIs by stratified bootstrap (`get_interval_estimates`, percentile method, {stats.REPS:,} "
        f"resamples, seed {stats.SEED}). With n seeds a bootstrap has at most C(2n−1, n) distinct resamples "
        "(10 for 3 seeds): read these CIs as rough. Probability of improvement P(A better than B) = P(A > B) + "
        "½·P(A = B) over all pairs of their seeds (`metrics.probability_of_improvement`, Mann–Whitney U / "
        "(n_A·n_B)), for the metrics with a better direction ("
        + ", ".join(f"`{m}` {'higher' if d > 0 else 'lower'}" for m, d in directions.items())
        + " is better), its CI from independent stratified resampling of A and B.",
        "",
    ]
    per_group = []
    for g in groups:
        values, _ = agg.eval_values(g)
        per_group.append(values)
    ns = sorted({n for v in per_group for n in v}, key=agg._n_key)
    comparisons: list[dict[str, Any]] = []
    profiles_out: dict[str, Any] = {}
    if not ns:
        return md + ["No evaluation data.", ""]
    for n in ns:
        md += [f"### N = {n}", ""]
        estimates: dict[str, dict[str, dict[str, float]]] = {}
        rows = []
        for g, values, gdata in zip(groups, per_group, data["groups"], strict=True):
            metrics = values.get(n, {})
            keyed = {m: v for m, v in metrics.items() if v}
            est = stats.interval_estimates(keyed) if keyed else {}
            gdata.setdefault("stats", {})[n] = {
                m: {**e, "std": agg.stats(keyed[m])["std"], "values": keyed[m]} for m, e in est.items()
            }
            for m in _metric_order(list(est)):
                e = est[m]
                s = agg.stats(keyed[m])
                estimates.setdefault(m, {})[g.label] = e
                rows.append(
                    [
                        g.label,
                        m,
                        fmt(e["iqm"]),
                        _ci(e["iqm_lo"], e["iqm_hi"]),
                        f"{fmt(s['mean'])} ± {fmt(s['std'])}",
                        _ci(e["mean_lo"], e["mean_hi"]),
                        e["n"],
                    ]
                )
        md += _table(
            ["group", "metric", "IQM", "IQM 95% CI (bootstrap)", "mean ± std", "mean 95% CI (bootstrap)", "seeds"], rows
        )
        if estimates:
            png = plot_interval_estimates(
                {m: estimates[m] for m in _metric_order(list(estimates))},
                fig_dir / f"iqm_n{_slug(n)}.png",
                f"IQM and 95% stratified-bootstrap CI over seeds, N = {n}",
            )
            md += [f"![IQM, N = {n}]({_rel(png, out)})", ""]

        # probability of improvement and performance profiles: between the groups of one task
        by_task: dict[str, list[int]] = {}
        for i, g in enumerate(groups):
            if per_group[i].get(n):
                by_task.setdefault(g.identity[0], []).append(i)
        poi_rows: list[dict[str, Any]] = []
        for task, idx in by_task.items():
            for a_pos, ia in enumerate(idx):
                for ib in idx[a_pos + 1 :]:
                    for m, sign in directions.items():
                        va, vb = per_group[ia][n].get(m), per_group[ib][n].get(m)
                        if not va or not vb:
                            continue
                        p = stats.probability_of_improvement([sign * x for x in va], [sign * x for x in vb])
                        row = {
                            "task": task,
                            "n_agents": n,
                            "metric": m,
                            "better": "higher" if sign > 0 else "lower",
                            "a": groups[ia].label,
                            "b": groups[ib].label,
                            "n_a": len(va),
                            "n_b": len(vb),
                            **p,
                        }
                        comparisons.append(row)
                        poi_rows.append(row)
        if poi_rows:
            md += ["Probability of improvement:", ""]
            md += _table(
                ["metric (better)", "A", "B", "P(A better than B)", "95% CI", "seeds A, B"],
                [
                    [
                        f"{r['metric']} ({r['better']})",
                        r["a"],
                        r["b"],
                        fmt(r["p"]),
                        _ci(r["lo"], r["hi"]),
                        f"{r['n_a']}, {r['n_b']}",
                    ]
                    for r in poi_rows
                ],
            )
            png = plot_probability_of_improvement(
                poi_rows, fig_dir / f"poi_n{_slug(n)}.png", f"Probability of improvement, N = {n}"
            )
            md += [f"![probability of improvement, N = {n}]({_rel(png, out)})", ""]
        for task, idx in by_task.items():
            metric = next((m for m in PROFILE_METRICS if all(per_group[i][n].get(m) for i in idx)), None)
            if metric is None:
                continue
            scores = {groups[i].label: per_group[i][n][metric] for i in idx}
            taus = stats.taus_for(scores)
            prof = stats.performance_profile(scores, taus)
            profiles_out.setdefault(n, {})[task] = {"metric": metric, "taus": taus.tolist(), "profiles": prof}
            png = plot_performance_profile(
                taus,
                prof,
                metric,
                fig_dir / f"profile_{_slug(task)}_{metric}_n{_slug(n)}.png",
                f"{task}: performance profile of {metric}, N = {n} (95% bootstrap bands)",
            )
            md += [
                f"Performance profile of `{metric}` ({task}): the fraction of runs with a score above τ.",
                "",
                f"![performance profile, {task}, N = {n}]({_rel(png, out)})",
                "",
            ]
    data["comparisons"] = comparisons
    data["profiles"] = profiles_out
    return md


def _baseline_rows(runs: Sequence[Run]) -> tuple[list[str], list[list[Any]]]:
    """``(columns, rows)``: each baseline's final metrics per N; the columns are the metrics the evaluations list
    (the task's, in its order)."""
    columns = _metric_order([str(m) for r in runs for m in (r.eval or {}).get("metrics", []) if m != "return"])
    acc: dict[tuple[str, str], dict[str, list[float]]] = {}
    for r in runs:
        for name, b in ((r.eval or {}).get("baselines") or {}).items():
            for n, s in b.get("summary", {}).items():
                for k in columns:
                    v = s.get(k) if isinstance(s, dict) else None
                    if isinstance(v, dict) and agg._number(v.get("mean")):
                        acc.setdefault((name, n), {}).setdefault(k, []).append(v["mean"])
    rows = []
    for (name, n), m in sorted(acc.items(), key=lambda kv: (kv[0][0], agg._n_key(kv[0][1]))):
        rows.append([name, n, *(fmt(agg.stats(m[k])["mean"]) if k in m else "—" for k in columns)])
    return columns, rows


def _clean(obj: Any) -> Any:
    """NaN/inf → None so the JSON is strict."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
