"""The rliable section of a report: per N, the IQM with stratified-bootstrap CIs of every group and metric,
the probability of improvement between the groups of one task, and performance profiles.

:func:`compute` makes the numbers (no Markdown, no figures); :func:`section` writes them (its figures
through an :class:`~scarlib.report.safety.OutputDir`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from scarlib.report import aggregate as agg
from scarlib.report import stats
from scarlib.report.markdown import ci, fmt, metric_order, rel, table
from scarlib.report.plots import plot_interval_estimates, plot_performance_profile, plot_probability_of_improvement
from scarlib.report.safety import OutputDir, slug

#: The score of the performance profiles: the first of these that every group of a task has.
PROFILE_METRICS = ("return", "reward_mean")
TITLE = "## Interquartile mean, probability of improvement, performance profiles"


@dataclass
class AtN:
    """The statistics at one N: ``estimates[group index][metric]`` (IQM, CIs, std, values), the probabilities
    of improvement (``comparisons``) and ``profiles[task] = {"metric", "taus", "profiles"}``."""

    n: str
    estimates: list[dict[str, dict[str, Any]]]
    comparisons: list[dict[str, Any]] = field(default_factory=list)
    profiles: dict[str, dict[str, Any]] = field(default_factory=dict)


def estimates_of(values: dict[str, list[float]]) -> dict[str, dict[str, Any]]:
    """``{metric: IQM/mean estimates with CIs, std, values}`` of one group at one N (metrics with values)."""
    keyed = {m: v for m, v in values.items() if v}
    est = stats.interval_estimates(keyed) if keyed else {}
    return {m: {**e, "std": agg.stats(keyed[m])["std"], "values": keyed[m]} for m, e in est.items()}


def by_task(groups: Sequence[agg.Group], per_group: Sequence[dict[str, Any]], n: str) -> dict[str, list[int]]:
    """``{task: [indices of the groups with values at n]}``: who is compared with whom."""
    out: dict[str, list[int]] = {}
    for i, g in enumerate(groups):
        if per_group[i].get(n):
            out.setdefault(g.identity[0], []).append(i)
    return out


def comparisons_of(
    groups: Sequence[agg.Group], per_group: Sequence[dict[str, Any]], n: str, directions: dict[str, int]
) -> list[dict[str, Any]]:
    """P(A better than B) for every pair of groups of one task and every metric with a better direction."""
    rows = []
    for task, idx in by_task(groups, per_group, n).items():
        for a_pos, ia in enumerate(idx):
            for ib in idx[a_pos + 1 :]:
                for m, sign in directions.items():
                    va, vb = per_group[ia][n].get(m), per_group[ib][n].get(m)
                    if not va or not vb:
                        continue
                    p = stats.probability_of_improvement([sign * x for x in va], [sign * x for x in vb])
                    rows.append(
                        {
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
                    )
    return rows


def profiles_of(groups: Sequence[agg.Group], per_group: Sequence[dict[str, Any]], n: str) -> dict[str, dict[str, Any]]:
    """``{task: {"metric", "taus", "profiles"}}``: the performance profile of each task's groups (the first of
    :data:`PROFILE_METRICS` they all have)."""
    out = {}
    for task, idx in by_task(groups, per_group, n).items():
        metric = next((m for m in PROFILE_METRICS if all(per_group[i][n].get(m) for i in idx)), None)
        if metric is None:
            continue
        scores = {groups[i].label: per_group[i][n][metric] for i in idx}
        taus = stats.taus_for(scores)
        out[task] = {"metric": metric, "taus": taus, "profiles": stats.performance_profile(scores, taus)}
    return out


def compute(groups: Sequence[agg.Group], directions: dict[str, int]) -> list[AtN]:
    """The statistics at every N any group was evaluated at (needs rliable: :func:`stats.available`)."""
    per_group = [agg.eval_values(g)[0] for g in groups]
    ns = sorted({n for v in per_group for n in v}, key=agg.n_key)
    return [
        AtN(
            n,
            [estimates_of(values.get(n, {})) for values in per_group],
            comparisons_of(groups, per_group, n, directions),
            profiles_of(groups, per_group, n),
        )
        for n in ns
    ]


def record(results: Sequence[AtN], data: dict[str, Any]) -> None:
    """Put the numbers into report.json's ``data``: per group ``stats[N]``, ``comparisons``, ``profiles``."""
    for at in results:
        for gdata, est in zip(data["groups"], at.estimates, strict=True):
            gdata.setdefault("stats", {})[at.n] = est
    if results:
        data["comparisons"] = [row for at in results for row in at.comparisons]
        data["profiles"] = {
            at.n: {t: {**p, "taus": p["taus"].tolist()} for t, p in at.profiles.items()}
            for at in results
            if at.profiles
        }


def intro(directions: dict[str, int]) -> list[str]:
    """What the section's numbers are and how they are computed."""
    better = ", ".join(f"`{m}` {'higher' if d > 0 else 'lower'}" for m, d in directions.items())
    return [
        "Scores: each run's final evaluation, one score per seed (the values of the Evaluation tables: "
        "eval/eval.json's mean over its evaluation episodes, else the last periodic evaluation); each group is "
        "one task. Computed with rliable (Agarwal et al., NeurIPS 2021): IQM = `rliable.metrics.aggregate_iqm` "
        "(25% trimmed mean: floor(n/4) scores cut from each end; with 3 seeds none is cut, so the IQM is the "
        f"mean); 95% CIs by stratified bootstrap (`get_interval_estimates`, percentile method, {stats.REPS:,} "
        f"resamples, seed {stats.SEED}). With n seeds a bootstrap has at most C(2n−1, n) distinct resamples "
        "(10 for 3 seeds): read these CIs as rough. Probability of improvement P(A better than B) = P(A > B) + "
        "½·P(A = B) over all pairs of their seeds (`metrics.probability_of_improvement`, Mann–Whitney U / "
        f"(n_A·n_B)), for the metrics with a better direction ({better} is better), its CI from independent "
        "stratified resampling of A and B.",
        "",
    ]


def iqm_part(groups: Sequence[agg.Group], at: AtN, out: OutputDir) -> list[str]:
    """The IQM table at one N and its figure (``iqm_n<N>.png``)."""
    rows = []
    by_metric: dict[str, dict[str, dict[str, Any]]] = {}
    for g, est in zip(groups, at.estimates, strict=True):
        for m in metric_order(list(est)):
            e = est[m]
            s = agg.stats(e["values"])
            by_metric.setdefault(m, {})[g.label] = e
            mean = f"{fmt(s['mean'])} ± {fmt(s['std'])}"
            rows.append(
                [g.label, m, fmt(e["iqm"]), ci(e["iqm_lo"], e["iqm_hi"]), mean, ci(e["mean_lo"], e["mean_hi"]), e["n"]]
            )
    header = ["group", "metric", "IQM", "IQM 95% CI (bootstrap)", "mean ± std", "mean 95% CI (bootstrap)", "seeds"]
    md = table(header, rows)
    if by_metric:
        title = f"IQM and 95% stratified-bootstrap CI over seeds, N = {at.n}"
        png = plot_interval_estimates(by_metric, out.figure(f"iqm_n{slug(at.n)}.png"), title)
        md += [f"![IQM, N = {at.n}]({rel(png, out.root)})", ""]
    return md


def comparisons_part(at: AtN, out: OutputDir) -> list[str]:
    """The probability-of-improvement table at one N and its figure (``poi_n<N>.png``)."""
    if not at.comparisons:
        return []
    rows = [
        [f"{r['metric']} ({r['better']})", r["a"], r["b"], fmt(r["p"]), ci(r["lo"], r["hi"]), f"{r['n_a']}, {r['n_b']}"]
        for r in at.comparisons
    ]
    md = ["Probability of improvement:", ""]
    md += table(["metric (better)", "A", "B", "P(A better than B)", "95% CI", "seeds A, B"], rows)
    title = f"Probability of improvement, N = {at.n}"
    png = plot_probability_of_improvement(at.comparisons, out.figure(f"poi_n{slug(at.n)}.png"), title)
    return md + [f"![probability of improvement, N = {at.n}]({rel(png, out.root)})", ""]


def profiles_part(at: AtN, out: OutputDir) -> list[str]:
    """Each task's performance profile at one N (``profile_<task>_<metric>_n<N>.png``)."""
    md = []
    for task, p in at.profiles.items():
        metric = p["metric"]
        name = f"profile_{slug(task)}_{slug(metric)}_n{slug(at.n)}.png"
        title = f"{task}: performance profile of {metric}, N = {at.n} (95% bootstrap bands)"
        png = plot_performance_profile(p["taus"], p["profiles"], metric, out.figure(name), title)
        md += [
            f"Performance profile of `{metric}` ({task}): the fraction of runs with a score above τ.",
            "",
            f"![performance profile, {task}, N = {at.n}]({rel(png, out.root)})",
            "",
        ]
    return md


def section(groups: Sequence[agg.Group], directions: dict[str, int], data: dict[str, Any], out: OutputDir) -> list[str]:
    """The whole section (computed, recorded into ``data``, written); says so when rliable does not import."""
    md = [TITLE, ""]
    ok, why = stats.available()
    data["rliable"] = {"available": ok}
    if not ok:
        data["rliable"]["reason"] = why
        return md + [
            f"Not computed: rliable does not import here ({why}). Install it with "
            "`pip install 'rliable>=1.2' 'pandas<3'` and run scarlib-report again.",
            "",
        ]
    md += intro(directions)
    results = compute(groups, directions)
    record(results, data)
    if not results:
        return md + ["No evaluation data.", ""]
    for at in results:
        md += [f"### N = {at.n}", ""] + iqm_part(groups, at, out) + comparisons_part(at, out) + profiles_part(at, out)
    return md
