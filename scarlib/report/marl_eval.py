"""``marl_eval.json``: the raw-data layout that InstaDeep's marl-eval reads, as BenchMARL's ``JsonWriter``
writes it (``benchmarl/experiment/logger.py``)::

    {"scarlib": {"<task>": {"<algorithm>": {"seed_<seed>": {
        "step_0": {"step_count": <frames>, "<metric>": [<value>], ...},
        ...
        "step_<k-1>": {...},
        "absolute_metrics": {"<metric>": [<one value per evaluation episode>], ...}}}}}}

- ``<task>`` is the task's name; ``<algorithm>`` is ``<algorithm>_<mode>``, then ``_<observation>`` when the
  observation is not the task's default, then ``_<key>=<value>`` for any other setting that varies between
  groups (no commas: marl-eval refuses them; every key lower-case, as marl-eval lower-cases them itself);
  one ``seed_<seed>`` per run (BenchMARL's run key).
- ``step_<i>`` is the run's i-th **evaluation** (a metrics.csv row whose ``eval_*`` columns are filled):
  ``step_count`` = environment frames so far, and each evaluation metric under its own name (``eval_``
  dropped) as a one-value list: the mean over that evaluation's ``trainer.eval_envs`` episodes (metrics.csv
  keeps means only; marl-eval's README allows "1 element for a metric ... computed over multiple
  episodes"). Training-only columns (losses, the training reward) are not evaluation metrics and stay in
  report.json.
- ``absolute_metrics`` is the final policy's evaluation under the **same metric names**: one value per
  evaluation episode from ``eval/eval.json`` at the training N when the run has one (``scarlib-eval``),
  else the last periodic evaluation's values.

marl-eval needs, within one environment, the same metrics in every step and in ``absolute_metrics``
(``DiagnoseData.check_metric``; ``create_matrices_for_rliable`` looks every absolute metric up in every step:
the ``KeyError 'mean_<metric>'`` otherwise), the same number of steps in every run (``check_steps``), the
same runs under every algorithm (``check_runs``; the runs are looked up by the first algorithm's run names)
and the same algorithms in every task (``check_algo``). :func:`to_marl_eval` keeps the metrics that every
step and every run has, and the evaluations that every run has (the first ``k``), and leaves out a run with
no periodic evaluation (an unreadable metrics.csv) when others have some; what it left out, and any
mismatch of runs or algorithms that it cannot fix without dropping runs, is in its ``notes``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, TypeGuard

from scarlib.report.aggregate import Group
from scarlib.report.collect import Run

ENV_NAME = "scarlib"
EVAL_PREFIX = "eval_"
ABSOLUTE = "absolute_metrics"
#: eval.json result keys that are not metrics
_NOT_METRICS = ("n_agents", "seed", "series")


def _finite(v: Any) -> TypeGuard[float]:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _name_part(v: Any) -> str:
    if isinstance(v, (list, tuple)):
        return "[" + ";".join(_name_part(x) for x in v) + "]"
    return str(v).replace(",", ";")


def algorithm_name(group: Group) -> str:
    task, algo, mode, obs = group.identity
    name = f"{algo}_{mode}" + (f"_{obs}" if obs != task else "")
    name += "".join(f"_{k}={_name_part(v)}" for k, v in group.extra.items())
    return name.replace(",", ";").lower()


def evaluation_steps(run: Run) -> list[dict[str, Any]]:
    """The run's periodic evaluations: ``[{"step_count": frames, metric: [value], ...}]`` in order."""
    steps = []
    for row in run.metrics:
        values = {
            col[len(EVAL_PREFIX) :].lower(): [float(row[col])]
            for col in run.metric_columns
            if col.startswith(EVAL_PREFIX) and _finite(row.get(col))
        }
        if values:
            frames = row.get("frames")  # an integer in every row: collect.read_csv checks it
            steps.append({"step_count": int(frames) if _finite(frames) else 0, **values})
    return steps


def absolute_metrics(run: Run, steps: Sequence[dict[str, Any]] | None = None) -> tuple[dict[str, list[float]], str]:
    """``(metrics, source)``: per evaluation episode from eval/eval.json at the training N, else the last
    periodic evaluation (``steps``, default :func:`evaluation_steps`)."""
    ev = run.eval
    if ev and ev.get("results"):
        n_train = ev.get("train_n_agents", run.flat.get("task.n_agents"))
        ns = sorted({r["n_agents"] for r in ev["results"]})
        n = n_train if n_train in ns else ns[0]
        rows = sorted((r for r in ev["results"] if r["n_agents"] == n), key=lambda r: r["seed"])
        keys = [k for k in rows[0] if k not in _NOT_METRICS]
        out = {}
        for k in keys:
            values = [float(r[k]) for r in rows if _finite(r.get(k))]
            if values:
                out[k.lower()] = values
        return out, f"eval/eval.json (N={n}, {len(rows)} episodes)"
    steps = evaluation_steps(run) if steps is None else steps
    if steps:
        return {k: list(v) for k, v in steps[-1].items() if k != "step_count"}, "last periodic evaluation"
    return {}, "none"


def run_entry(run: Run) -> dict[str, Any]:
    """One run's ``{"step_<i>": ..., "absolute_metrics": ...}`` (before :func:`to_marl_eval` makes the
    metrics and steps of all runs agree)."""
    steps = evaluation_steps(run)
    entry: dict[str, Any] = {f"step_{i}": s for i, s in enumerate(steps)}
    entry[ABSOLUTE] = absolute_metrics(run, steps)[0]
    return entry


def _run_key(run: Run, taken: dict[str, Any]) -> str:
    key = f"seed_{run.seed}"
    suffix = 1
    while key in taken:  # two runs with the same seed: keep both
        key = f"seed_{run.seed}_{suffix}"
        suffix += 1
    return key


Entry = tuple[str, str, str, dict[str, Any]]  # (task, algorithm, run key, the run's entry)


def build_entries(groups: Sequence[Group]) -> tuple[list[tuple[Group, Run, dict[str, Any]]], list[str]]:
    """Every run's :func:`run_entry`, less the runs without periodic evaluations when some run has some
    (marl-eval needs steps); ``(built, notes)``."""
    built = [(g, run, run_entry(run)) for g in groups for run in g.runs]
    if not any(len(e) > 1 for _, _, e in built):
        return built, []
    empty = [run for _, run, e in built if len(e) == 1]
    notes = []
    if empty:
        notes.append(
            "runs without any periodic evaluation in metrics.csv, left out: "
            + ", ".join(run.path.name for run in empty)
        )
    return [b for b in built if len(b[2]) > 1], notes


def nest(built: Sequence[tuple[Group, Run, dict[str, Any]]]) -> dict[str, Any]:
    """``{task: {algorithm: {run key: entry}}}`` (task names lower-cased, as marl-eval reads them)."""
    env: dict[str, Any] = {}
    for g, run, entry in built:
        runs = env.setdefault(g.identity[0].lower(), {}).setdefault(algorithm_name(g), {})
        runs[_run_key(run, runs)] = entry
    return env


def same_steps(entries: Sequence[Entry]) -> list[str]:
    """Keep the first ``k`` evaluation steps of every run (``k``: the fewest any run has), in place; the notes."""
    counts = {(t, a, r): sum(1 for s in e if s != ABSOLUTE) for t, a, r, e in entries}
    k = min(counts.values())
    notes = []
    if len(set(counts.values())) > 1:
        longer = sorted(f"{t}/{a}/{r} ({c})" for (t, a, r), c in counts.items() if c > k)
        notes.append(
            f"runs have different numbers of evaluations ({min(counts.values())}..{max(counts.values())}): "
            f"only the first {k} are kept (runs with more: {', '.join(longer)})"
        )
    for t, a, r, e in entries:
        for i in range(k, counts[(t, a, r)]):
            del e[f"step_{i}"]
    if k == 0:
        notes.append("no run has a periodic evaluation (trainer.eval_every=0?): marl-eval needs at least one step")
    return notes


def same_metrics(entries: Sequence[Entry]) -> list[str]:
    """Keep the metrics every step and ``absolute_metrics`` of every run has, in place (``absolute_metrics``
    sorted by name); the notes."""
    per_block = [set(block) - {"step_count"} for _, _, _, e in entries for block in e.values()]
    common = set.intersection(*per_block) if per_block else set()
    dropped = sorted(set.union(*per_block) - common) if per_block else []
    notes = []
    if dropped:
        notes.append(
            "metrics not in every evaluation step and absolute_metrics of every run, left out: " + ", ".join(dropped)
        )
    for _, _, _, e in entries:
        for block in e.values():
            for m in [m for m in block if m != "step_count" and m not in common]:
                del block[m]
        e[ABSOLUTE] = {m: e[ABSOLUTE][m] for m in sorted(e[ABSOLUTE])}
    return notes


def mismatch_notes(env: dict[str, Any]) -> list[str]:
    """What cannot be made consistent without dropping runs or algorithms: said, not hidden."""
    notes = []
    for t, algos in env.items():
        seed_sets = {a: sorted(runs) for a, runs in algos.items()}
        if len({tuple(v) for v in seed_sets.values()}) > 1:
            notes.append(
                f"task {t}: the algorithms have different runs ("
                + "; ".join(f"{a}: {', '.join(v)}" for a, v in seed_sets.items())
                + "): marl-eval looks every algorithm's runs up by the first one's names"
            )
    algo_sets = {t: sorted(algos) for t, algos in env.items()}
    if len({tuple(v) for v in algo_sets.values()}) > 1:
        notes.append(
            "the tasks have different algorithms ("
            + "; ".join(f"{t}: {', '.join(v)}" for t, v in algo_sets.items())
            + "): marl-eval compares only the algorithms every task has"
        )
    return notes


def to_marl_eval(groups: Sequence[Group], env_name: str = ENV_NAME) -> tuple[dict[str, Any], list[str]]:
    """``(data, notes)``: the marl-eval raw data of ``groups`` and what was left out to make it consistent."""
    built, notes = build_entries(groups)
    env = nest(built)
    entries = [(t, a, r, e) for t, algos in env.items() for a, runs in algos.items() for r, e in runs.items()]
    if not entries:
        return {env_name: env}, notes
    notes += same_steps(entries)
    notes += same_metrics(entries)
    notes += mismatch_notes(env)
    return {env_name: env}, notes
