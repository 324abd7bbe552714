"""Group runs across seeds and aggregate: mean, std (sample, ddof=1) and a 95% t-interval over seeds (the
interquartile mean and its bootstrap CIs: :mod:`scarlib.report.stats`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from scarlib.report.collect import NON_EXPERIMENT_KEYS, Run

# Two-sided 95% Student-t critical values by degrees of freedom (1..30); 1.96 beyond.
_T95 = [
    12.706,
    4.303,
    3.182,
    2.776,
    2.571,
    2.447,
    2.365,
    2.306,
    2.262,
    2.228,
    2.201,
    2.179,
    2.160,
    2.145,
    2.131,
    2.120,
    2.110,
    2.101,
    2.093,
    2.086,
    2.080,
    2.074,
    2.069,
    2.064,
    2.060,
    2.056,
    2.052,
    2.048,
    2.045,
    2.042,
]


def t95(df: int) -> float:
    return _T95[df - 1] if 1 <= df <= len(_T95) else 1.96


def stats(values: Sequence[float]) -> dict[str, float]:
    """``mean``, ``std`` (ddof=1), ``ci95`` half-width (t-interval; nan for one value), ``n``."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    n = len(v)
    if n == 0:
        return {"mean": math.nan, "std": math.nan, "ci95": math.nan, "n": 0}
    std = float(np.std(v, ddof=1)) if n > 1 else 0.0
    ci = t95(n - 1) * std / math.sqrt(n) if n > 1 else math.nan
    return {"mean": float(np.mean(v)), "std": std, "ci95": ci, "n": n}


def _hashable(v: Any) -> Any:
    return tuple(_hashable(x) for x in v) if isinstance(v, list) else v


def config_table(runs: Sequence[Run]) -> tuple[dict[str, list[Any]], dict[str, Any]]:
    """``(varying, fixed)``: keys whose value differs across runs (values per run) and the common ones."""
    flats = [r.flat for r in runs]
    keys = sorted(set().union(*flats))
    varying, fixed = {}, {}
    for k in keys:
        values = [f.get(k, "—") for f in flats]
        if len({repr(_hashable(v)) for v in values}) > 1:
            varying[k] = values
        else:
            fixed[k] = values[0]
    return varying, fixed


@dataclass
class Group:
    """Runs of one experiment across seeds."""

    key: tuple[Any, ...]
    label: str
    identity: tuple[str, str, str, str]
    extra: dict[str, Any]
    runs: list[Run]

    @property
    def seeds(self) -> list[int]:
        return [r.seed for r in self.runs]


def group_runs(runs: Sequence[Run]) -> list[Group]:
    """Group by (task, algorithm, mode, observation) + any other config key that varies among runs of the same
    (task, algorithm, mode, observation) — not the seed, and not keys that differ only because the algorithm does
    (e.g. DQN's ``updates_per_iteration`` against PPO's ``epochs``)."""
    varying, _ = config_table(runs)
    by_identity: dict[tuple, list[int]] = {}
    for i, run in enumerate(runs):
        by_identity.setdefault(run.identity, []).append(i)

    def varies_within_identity(k: str) -> bool:
        return any(len({repr(_hashable(varying[k][i])) for i in idx}) > 1 for idx in by_identity.values())

    extra_keys = [
        k
        for k in varying
        if k.split(".")[0] not in NON_EXPERIMENT_KEYS
        and k not in ("task.name", "algorithm.name", "mode.name", "observation.name")
        and not k.endswith("_target_")
        and varies_within_identity(k)
    ]
    groups: dict[tuple, Group] = {}
    for i, run in enumerate(runs):
        extra = {k: varying[k][i] for k in extra_keys}
        key = (*run.identity, *(repr(_hashable(v)) for v in extra.values()))
        if key not in groups:
            task, algo, mode, obs = run.identity
            label = f"{task}/{algo}/{mode}/{obs}" + "".join(f" {k}={v}" for k, v in extra.items())
            groups[key] = Group(key, label, run.identity, extra, [])
        groups[key].runs.append(run)
    for g in groups.values():
        g.runs.sort(key=lambda r: (r.seed, str(r.path)))
    return list(groups.values())


@dataclass
class DuplicateSeed:
    """Runs of one group with the same seed: ``kept`` is counted, ``dropped`` are left out of every statistic."""

    group: str
    seed: int
    kept: Run
    dropped: list[Run]


def dedupe_seeds(groups: Sequence[Group]) -> list[DuplicateSeed]:
    """Keep one run per seed in each group (in place), so that no statistic counts a seed twice.

    Runs with the same seed are copies of one experiment, not independent samples: of each seed's runs the
    group keeps the first in its order (by path, :func:`group_runs` sorts them so) and drops the others.
    Returns what was dropped, per group and seed."""
    found: list[DuplicateSeed] = []
    for g in groups:
        by_seed: dict[int, list[Run]] = {}
        for r in g.runs:
            by_seed.setdefault(r.seed, []).append(r)
        found += [DuplicateSeed(g.label, s, rs[0], rs[1:]) for s, rs in by_seed.items() if len(rs) > 1]
        g.runs = [rs[0] for rs in by_seed.values()]
    return found


def curve_columns(runs: Sequence[Run]) -> list[str]:
    """Reward columns of metrics.csv: ``reward_mean`` and each reward component's ``<c>_mean``."""
    cols: list[str] = []
    for r in runs:
        for c in r.metric_columns:
            if (c == "reward_mean" or (c.endswith("_mean") and not c.startswith("eval_"))) and c not in cols:
                cols.append(c)
    return cols


def learning_curve(group: Group, column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(iterations, mean, std) over seeds, on the iterations all seeds reached."""
    series = [
        np.array([row.get(column, math.nan) for row in r.metrics], dtype=float)
        for r in group.runs
        if r.metrics and column in r.metric_columns
    ]
    if not series:
        return None
    length = min(len(s) for s in series)
    stack = np.stack([s[:length] for s in series])
    first = next(r for r in group.runs if r.metrics and column in r.metric_columns)
    iters = np.array([row["iteration"] for row in first.metrics[:length]], dtype=float)
    std = np.nanstd(stack, axis=0, ddof=1) if len(series) > 1 else np.zeros(length)
    return iters, np.nanmean(stack, axis=0), std


def run_eval_values(run: Run) -> tuple[str, dict[str, dict[str, float]]]:
    """``(source, {N: {metric: value}})`` for one run: eval.json's per-N means over eval seeds, else the
    training's ``eval_*`` columns of metrics.csv's last row (at the training N)."""
    if run.eval and run.eval.get("summary"):
        out = {}
        for n, s in run.eval["summary"].items():
            out[str(n)] = {k: v["mean"] for k, v in s.items() if isinstance(v, dict) and is_number(v.get("mean"))}
        return "eval/eval.json", out
    last = run.metrics[-1] if run.metrics else {}
    n = run.flat.get("task.n_agents", "?")
    values = {
        c[len("eval_") :]: last[c]
        for c in run.metric_columns
        if c.startswith("eval_") and c in last and math.isfinite(last[c])
    }
    return "metrics.csv (last row, eval_*)", ({str(n): values} if values else {})


def eval_values(group: Group) -> tuple[dict[str, dict[str, list[float]]], list[str]]:
    """``({N: {metric: [one value per run, in the group's run order]}}, sources)``: each run's final
    evaluation (:func:`run_eval_values`), the scores that every statistic over seeds is computed from."""
    per_n: dict[str, dict[str, list[float]]] = {}
    sources = []
    for run in group.runs:
        source, values = run_eval_values(run)
        sources.append(source)
        for n, metrics in values.items():
            for k, v in metrics.items():
                per_n.setdefault(n, {}).setdefault(k, []).append(v)
    return dict(sorted(per_n.items(), key=lambda kv: n_key(kv[0]))), sources


def eval_table(group: Group) -> tuple[dict[str, dict[str, dict[str, float]]], list[str]]:
    """``({N: {metric: stats over seeds}}, sources)``."""
    per_n, sources = eval_values(group)
    return {n: {k: stats(v) for k, v in m.items()} for n, m in per_n.items()}, sources


def is_number(v: Any) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def n_key(n: str) -> tuple[int, str]:
    """Sort key of an N (a number of agents, as a string): numerically, anything else after."""
    return (int(n), "") if n.isdigit() else (10**9, n)


def timing_stats(group: Group) -> dict[str, dict[str, float]]:
    """Per run totals (wall/collect/train/eval s) and mean agent_steps_per_s; stats over seeds."""
    per: dict[str, list[float]] = {}
    for r in group.runs:
        if not r.timings:
            continue
        for col in ("wall_s", "collect_s", "train_s", "eval_s"):
            vals = [t.get(col, math.nan) for t in r.timings]
            if all(math.isnan(v) for v in vals):
                continue
            per.setdefault(col, []).append(float(np.nansum(vals)))
        sps = [t.get("agent_steps_per_s", math.nan) for t in r.timings]
        per.setdefault("agent_steps_per_s", []).append(float(np.nanmean(sps)))
        steps, wall = r.summary.get("agent_steps"), r.summary.get("wall_s")
        if is_number(steps) and is_number(wall) and wall:
            per.setdefault("agent_steps_per_wall_s", []).append(steps / wall)
    return {k: stats(v) for k, v in per.items()}
