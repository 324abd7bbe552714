"""Matplotlib (Agg) figures for evaluation and reports."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

#: Line style of each baseline in the evaluation plots (the policy is the solid line with its ± std band).
BASELINE_STYLES = (("random", ":"), ("stand_still", "--"), ("heuristic", (0, (5, 1, 1, 1, 1, 1))))


def _arr(values: Any) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=float)


def _band(ax, x, mean, std, label, **kw) -> None:
    line = ax.plot(x, mean, label=label, **kw)[0]
    ax.fill_between(x, mean - std, mean + std, alpha=0.2, color=line.get_color(), linewidth=0)


def _finish(fig, ax, path: Path, xlabel: str, ylabel: str, title: str, legend: dict[str, Any]) -> Path:
    """Label, legend, grid, save and close one figure."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(**legend)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_eval(result: Mapping[str, Any], mean_series: Mapping[str, Mapping[str, Any]], out_dir: Path) -> list[Path]:
    """Per N: min and mean ``d_i`` over time (mean ± std over seeds, δ marked), then one figure per metric the
    task adds to the common ones (``result["metrics"]``, e.g. the leader task's ``leader_distance_mean``).

    ``mean_series[N][who][metric] = {"mean": [...], "std": [...]}``
    with ``who`` in policy / random / stand_still / heuristic (the baselines that are there are drawn).
    """
    from scarlib.envs.task import COMMON_METRICS

    own = [m for m in result.get("metrics", []) if m not in COMMON_METRICS and m not in ("reward_mean", "return")]
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    for n, by_who in mean_series.items():
        written.append(_plot_nn_dist(result, n, by_who, out_dir))
        written += [_plot_metric(result, n, by_who, metric, out_dir) for metric in own if metric in by_who["policy"]]
    return written


def _baselines(ax: Any, steps: np.ndarray, by_who: Mapping[str, Any], key: str, color: str, label: str) -> None:
    """The baselines' means of ``key``, thin and in ``color``, one line style each."""
    for who, style in BASELINE_STYLES:
        if who in by_who and key in by_who[who]:
            mean = _arr(by_who[who][key]["mean"])
            ax.plot(steps, mean, linestyle=style, color=color, alpha=0.6, linewidth=1, label=f"{who}{label}")


def _plot_nn_dist(result: Mapping[str, Any], n: str, by_who: Mapping[str, Any], out_dir: Path) -> Path:
    pol, delta = by_who["policy"], float(result["delta"])
    steps = np.arange(len(pol["nn_dist_mean"]["mean"]))
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    for key, label, color in (("nn_dist_mean", "mean $d_i$", "tab:blue"), ("nn_dist_min", "min $d_i$", "tab:orange")):
        _band(ax, steps, _arr(pol[key]["mean"]), _arr(pol[key]["std"]), f"policy: {label}", color=color)
        _baselines(ax, steps, by_who, key, color, f": {label}")
    ax.axhline(delta, color="k", linestyle="-.", linewidth=1, label=f"δ = {delta:g}")
    ax.axhline(2 * delta, color="grey", linestyle="-.", linewidth=0.8, label="2δ")
    title = f"{result['task']} — N = {n} (mean ± std over {result.get('seeds', '?')} seeds)"
    path = out_dir / f"nn_dist_n{n}.png"
    return _finish(
        fig, ax, path, "step", "mean distance to the k nearest neighbours", title, {"fontsize": 7, "ncol": 2}
    )


def _plot_metric(result: Mapping[str, Any], n: str, by_who: Mapping[str, Any], metric: str, out_dir: Path) -> Path:
    d = by_who["policy"][metric]
    steps = np.arange(len(d["mean"]))
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    _band(ax, steps, _arr(d["mean"]), _arr(d["std"]), "policy", color="tab:green")
    _baselines(ax, steps, by_who, metric, "tab:green", "")
    path = out_dir / f"{metric}_n{n}.png"
    return _finish(fig, ax, path, "step", metric, f"{result['task']} — N = {n}", {"fontsize": 8})


def plot_learning_curve(
    curves: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]], column: str, path: Path
) -> Path:
    """One line per group: ``curves[label] = (iterations, mean, std)`` of ``column`` over seeds."""
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    for label, (x, mean, std) in curves.items():
        _band(ax, x, mean, std, label)
    return _finish(fig, ax, path, "iteration", column, f"{column} (mean ± std over seeds)", {"fontsize": 7})


def plot_interval_estimates(estimates: Mapping[str, Mapping[str, Mapping[str, float]]], path: Path, title: str) -> Path:
    """One panel per metric, one row per group: the IQM (dot) and its 95% bootstrap CI (bar).

    ``estimates[metric][label] = {"iqm", "iqm_lo", "iqm_hi", ...}`` (:func:`scarlib.report.stats.interval_estimates`).
    """
    metrics = list(estimates)
    labels = sorted({label for m in metrics for label in estimates[m]})
    cols = min(3, max(1, len(metrics)))
    rows = (len(metrics) + cols - 1) // cols
    fig, axes = plt.subplots(
        rows, cols, figsize=(4.2 * cols, 0.5 + (0.45 * len(labels) + 0.9) * rows), dpi=100, squeeze=False
    )
    colors = {label: f"C{i}" for i, label in enumerate(labels)}
    for ax, metric in zip(axes.flat, metrics, strict=False):
        for y, label in enumerate(labels):
            e = estimates[metric].get(label)
            if e is None:
                continue
            ax.plot(
                [e["iqm_lo"], e["iqm_hi"]], [y, y], color=colors[label], linewidth=6, alpha=0.45, solid_capstyle="butt"
            )
            ax.plot([e["iqm"]], [y], "o", color=colors[label], markersize=5)
        ax.set_yticks(range(len(labels)))
        ax.set_yticklabels(labels if ax in axes[:, 0] else [""] * len(labels), fontsize=7)
        ax.set_ylim(-0.6, len(labels) - 0.4)
        ax.set_title(metric, fontsize=9)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(alpha=0.3, axis="x")
    for ax in list(axes.flat)[len(metrics) :]:
        ax.axis("off")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_probability_of_improvement(rows: list[dict[str, Any]], path: Path, title: str) -> Path:
    """One bar per comparison: P(A better than B) and its 95% bootstrap CI, 0.5 (no difference) marked.

    ``rows = [{"a", "b", "metric", "better", "p", "lo", "hi"}]``."""
    fig, ax = plt.subplots(figsize=(9, 0.9 + 0.6 * max(1, len(rows))), dpi=100)
    for y, r in enumerate(rows):
        ax.plot([r["lo"], r["hi"]], [y, y], color="tab:blue", linewidth=6, alpha=0.45, solid_capstyle="butt")
        ax.plot([r["p"]], [y], "o", color="tab:blue", markersize=5)
    ax.axvline(0.5, color="grey", linestyle="--", linewidth=1)
    ax.set_yticks(range(len(rows)))
    ax.set_yticklabels(
        [f"{r['metric']} ({r.get('better', '?')} is better)\nA = {r['a']}\nB = {r['b']}" for r in rows], fontsize=7
    )
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.6, len(rows) - 0.4)
    ax.set_xlabel("P(A better than B)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_performance_profile(
    taus: Any, profiles: Mapping[str, Mapping[str, Any]], metric: str, path: Path, title: str
) -> Path:
    """Fraction of runs with a score above τ, one line (and its 95% bootstrap band) per group.

    ``profiles[label] = {"profile", "lo", "hi"}`` (:func:`scarlib.report.stats.performance_profile`)."""
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    x = np.asarray(taus, dtype=float)
    for label, p in profiles.items():
        line = ax.plot(x, _arr(p["profile"]), label=label, drawstyle="steps-post")[0]
        ax.fill_between(x, _arr(p["lo"]), _arr(p["hi"]), alpha=0.2, color=line.get_color(), linewidth=0, step="post")
    ax.set_ylim(-0.02, 1.02)
    return _finish(fig, ax, path, f"τ ({metric})", f"fraction of runs with {metric} > τ", title, {"fontsize": 7})


#: The panels of :func:`plot_resilience`: key, axis label.
RESILIENCE_PANELS = (
    ("reconvergence_steps", "re-convergence (steps)"),
    ("quality_after", "quality after (end / before)"),
    ("final", "main metric at the end"),
)


def plot_resilience(values: Mapping[str, Mapping[str, Any]], path: Path, title: str) -> Path:
    """One panel per :data:`RESILIENCE_PANELS` entry, one row per comparison: the mean over training seeds (bar),
    its std (error bar) and each seed's value (dots); a missing value (None: never re-converged) is left out.

    ``values[label][key] = [one value or None per training seed]``."""
    import textwrap

    labels = list(values)
    shown = [textwrap.fill(label, 44) for label in labels]  # group labels name every key that varies: wrapped
    height = 1.4 + sum(0.25 + 0.13 * s.count("\n") for s in shown)
    fig, axes = plt.subplots(
        1, len(RESILIENCE_PANELS), figsize=(3 + 3.4 * len(RESILIENCE_PANELS), height), dpi=100, layout="constrained"
    )
    for ax, (key, xlabel) in zip(axes, RESILIENCE_PANELS, strict=True):
        for y, label in enumerate(labels):
            v = _arr(values[label].get(key, []))
            v = v[np.isfinite(v)]
            if len(v) == 0:
                continue
            std = float(np.std(v, ddof=1)) if len(v) > 1 else 0.0
            ax.barh([y], [float(np.mean(v))], xerr=[std], color=f"C{y % 10}", alpha=0.45, capsize=3)
            ax.plot(v, np.full(len(v), y), "o", color=f"C{y % 10}", markersize=4)
        ax.set_yticks(range(len(labels)))
        ax.set_yticklabels(shown if ax is axes[0] else [""] * len(labels), fontsize=6)
        ax.set_ylim(-0.6, len(labels) - 0.4)
        ax.invert_yaxis()  # the first comparison on top, as in the tables
        ax.set_xlabel(xlabel, fontsize=8)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(alpha=0.3, axis="x")
    axes[1].axvline(1.0, color="grey", linestyle="--", linewidth=1)
    fig.suptitle(title, fontsize=9)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
