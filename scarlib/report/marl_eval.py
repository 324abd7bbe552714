"""Export in marl-eval's raw-data format (InstaDeep's marl-eval, as BenchMARL writes it)::

    {env_name: {task_name: {algorithm_name: {"run_<seed>": {
        "step_<i>": {"step_count": <int>, "<metric>": [<one value per evaluation episode>], ...},
        ...,
        "absolute_metrics": {"<metric>": [<one value per evaluation episode>], ...}}}}}}

Here ``env_name`` is ``"scarlib"``, ``task_name`` the task (with ``/<observation>`` appended),
``algorithm_name`` ``<algorithm>_<mode>`` (plus any other varying setting), ``step_<i>`` the i-th training
iteration (``step_count`` = environment frames so far; metrics: the training's ``reward_mean`` and reward
components, and the periodic evaluation's ``eval_*`` means when that iteration evaluated; one value each, as
the CSV keeps means only), and ``absolute_metrics`` the final evaluation: per evaluation seed (episode) from
``eval/eval.json`` at the training N (metric ``return`` = the episode's summed mean reward), else the last
``eval_*`` means of metrics.csv."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from scarlib.report.aggregate import Group


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def algorithm_name(group: Group) -> str:
    _, algo, mode, _ = group.identity
    return f"{algo}_{mode}" + "".join(f"_{k}={v}" for k, v in group.extra.items())


def run_entry(run) -> dict[str, Any]:
    entry: dict[str, Any] = {}
    skip = {"iteration", "frames", "agent_steps"}
    for i, row in enumerate(run.metrics):
        frames = row.get("frames", 0)  # an integer in every row: collect.read_csv checks it
        step: dict[str, Any] = {"step_count": int(frames) if _finite(frames) else None}
        for col in run.metric_columns:
            if col in skip:
                continue
            if (col == "reward_mean" or col.endswith("_mean") or col.startswith("eval_")) and _finite(
                row.get(col)
            ):
                step[col] = [float(row[col])]
        entry[f"step_{i}"] = step
    absolute: dict[str, list[float]] = {}
    ev = run.eval
    if ev and ev.get("results"):
        n_train = ev.get("train_n_agents", run.flat.get("task.n_agents"))
        ns = sorted({r["n_agents"] for r in ev["results"]})
        n = n_train if n_train in ns else ns[0]
        rows = sorted((r for r in ev["results"] if r["n_agents"] == n), key=lambda r: r["seed"])
        keys = [k for k in rows[0] if k not in ("n_agents", "seed", "series")]
        for k in keys:
            absolute[k] = [float(r[k]) if _finite(r.get(k)) else None for r in rows]
    elif run.metrics:
        last = run.metrics[-1]
        for col in run.metric_columns:
            if col.startswith("eval_") and _finite(last.get(col)):
                absolute[col[len("eval_") :]] = [float(last[col])]
    entry["absolute_metrics"] = absolute
    return entry


def to_marl_eval(groups: Sequence[Group], env_name: str = "scarlib") -> dict[str, Any]:
    out: dict[str, Any] = {env_name: {}}
    for g in groups:
        task, _, _, obs = g.identity
        algos = out[env_name].setdefault(f"{task}/{obs}", {})
        runs = algos.setdefault(algorithm_name(g), {})
        for run in g.runs:
            key = f"run_{run.seed}"
            suffix = 1
            while key in runs:  # two runs with the same seed: keep both
                key = f"run_{run.seed}_{suffix}"
                suffix += 1
            runs[key] = run_entry(run)
    return out
