"""Train presets over several seeds, evaluate them with the thesis protocol, and tabulate the results.

Two subcommands:

``run``
    For each preset x training seed: ``scarlib-train experiment=PRESET seed=S progress=false threads=1
    hydra.run.dir=ROOT/PRESET/seedS``, then ``scarlib-eval run_dir=ROOT/PRESET/seedS n_agents=[50,100,200]
    seeds=16 steps=100`` (a DTDE run, one parameter set per agent, is evaluated without ``n_agents``: at its own
    N, as ``scarlib-eval`` does by default). Up to ``--jobs`` train->eval chains run at once (each chain
    sequential), in the order given (presets first, then seeds). A run directory that already has
    ``summary.json`` is not trained again, and one whose ``eval/eval.json`` already holds the same protocol is
    not evaluated again. A failed training or evaluation is reported (its log under ``ROOT/_logs/`` and a
    ``ROOT/_status/PRESET-seedS.json`` marker) and not retried; a later ``run`` reports it again and skips it
    unless ``--retry-failed``. ``--stop-after MIN`` starts no new chain after MIN minutes; ``--table-out``
    rewrites the table each time every seed of a preset is done.

``table``
    Reads every run directory ``ROOT/PRESET/seedS`` (``summary.json``, ``timings.csv``, ``eval/eval.json``)
    and writes a markdown table: one row per preset x seed, one heuristic-baseline row per preset, the
    regenerating commands, and a short summary block between ``<!-- results:begin -->`` and
    ``<!-- results:end -->``. ``--readme README.md`` also replaces the text between the same markers in that
    file (when it has them). Every figure comes from the run directories' files.

Usage::

    python scripts/results.py run flocking_ctde_vdn flocking_ctde_dqn --seeds 0 1 2 --jobs 2 --root outputs/results
    python scripts/results.py table --root outputs/results --out docs/results.md
    python scripts/results.py table --root outputs/results --out docs/results.md --readme README.md
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import shlex
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

BEGIN = "<!-- results:begin -->"
END = "<!-- results:end -->"
EVAL_N = (50, 100, 200)
EVAL_SEEDS = 16
EVAL_STEPS = 100
#: The bar (issue 36): flocking mean d_i <= 1.8 delta (the thesis: 2), min >= 0.8 delta, means over N within 20%;
#: every task: collisions <= 1% (episode mean of collision_fraction).
AIM_MEAN, BAR_MIN, BAR_SPREAD, BAR_COLL = 1.8, 0.8, 0.20, 0.01
#: The original's leader-distance cut per N (SEED-NOTES: 4.36 -> 2.58, 8.12 -> 6.17 at N=98, 11.70 -> 9.68).
ORIGINAL_LEADER_CUT = {50: 1 - 2.58 / 4.36, 98: 1 - 6.17 / 8.12, 200: 1 - 9.68 / 11.70}
TIMED = ("train", "collect", "eval")  # timings.csv columns summed into the training time

_print_lock = threading.Lock()


def log(msg: str) -> None:
    """One timestamped line on stdout (thread-safe, flushed)."""
    with _print_lock:
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def tool(name: str) -> str:
    """The console script ``name`` beside this interpreter (the project's venv), else ``name`` on PATH."""
    here = Path(sys.executable).parent / name
    return str(here) if here.exists() else name


def quote(args: Sequence[str]) -> str:
    return " ".join(shlex.quote(a) for a in args)


# --------------------------------------------------------------------------------------------------- run


def train_args(preset: str, seed: int, run_dir: Path) -> list[str]:
    return [
        "scarlib-train",
        f"experiment={preset}",
        f"seed={seed}",
        "progress=false",
        "threads=1",
        f"hydra.run.dir={run_dir}",
    ]


def is_dtde(run_dir: Path) -> bool:
    """Whether the run has one parameter set per agent (``mode.name == dtde`` or ``mode.share_params: false``)."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.load(run_dir / ".hydra" / "config.yaml")
    mode = cfg.get("mode") or {}
    return str(mode.get("name", "")) == "dtde" or mode.get("share_params", True) is False


def eval_args(run_dir: Path) -> list[str]:
    args = ["scarlib-eval", f"run_dir={run_dir}"]
    if not is_dtde(run_dir):  # a DTDE policy runs only at its own N: scarlib-eval's default then
        args.append(f"n_agents=[{','.join(map(str, EVAL_N))}]")
    return [*args, f"seeds={EVAL_SEEDS}", f"steps={EVAL_STEPS}"]


def eval_done(run_dir: Path, dtde: bool) -> bool:
    """Whether ``eval/eval.json`` already holds this protocol (same N, seeds, steps) of the newest checkpoint."""
    path = run_dir / "eval" / "eval.json"
    if not path.is_file():
        return False
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    want = None if dtde else [str(n) for n in EVAL_N]
    have = sorted(doc.get("summary", {}), key=int)
    ok = doc.get("seeds") == EVAL_SEEDS and doc.get("steps") == EVAL_STEPS
    return ok and (want is None or have == want) and path.stat().st_mtime >= (run_dir / "summary.json").stat().st_mtime


@dataclass
class Outcome:
    preset: str
    seed: int
    status: str  # ok, failed, skipped-failed, not-started
    stage: str = ""
    message: str = ""
    seconds: dict[str, float] = field(default_factory=dict)


def _tail(path: Path, lines: int = 3) -> str:
    """The log's error lines (a traceback's last line, Hydra's ``In 'config': ...``), else its last lines."""
    try:
        text = [line.strip() for line in path.read_text(errors="replace").splitlines()[1:] if line.strip()]
    except OSError:
        return ""
    keys = ("error", "could not", "refus", "exception", "failed", "in 'config'")
    hits = [line for line in text if any(k in line.lower() for k in keys)]
    return " | ".join(hits[-lines:] if hits else text[-lines:])


def _step(args: list[str], logfile: Path) -> tuple[int, float]:
    logfile.parent.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    with logfile.open("w") as out:
        out.write(f"$ {quote(args)}\n")
        out.flush()
        rc = subprocess.call([tool(args[0]), *args[1:]], stdout=out, stderr=subprocess.STDOUT)
    return rc, time.monotonic() - start


def chain(preset: str, seed: int, root: Path, retry_failed: bool, deadline: float | None) -> Outcome:
    """Train (unless done) then evaluate (unless done) one preset x seed; never raises."""
    run_dir = root / preset / f"seed{seed}"
    marker = root / "_status" / f"{preset}-seed{seed}.json"
    logs = root / "_logs"
    if marker.is_file() and not retry_failed:
        prev = json.loads(marker.read_text())
        log(f"{preset} seed {seed}: failed before ({prev.get('stage')}: {prev.get('message')}); skipped")
        return Outcome(preset, seed, "skipped-failed", prev.get("stage", ""), prev.get("message", ""))
    if deadline is not None and time.time() > deadline:
        log(f"{preset} seed {seed}: not started (past --stop-after)")
        return Outcome(preset, seed, "not-started")
    out = Outcome(preset, seed, "ok")

    def fail(stage: str, message: str) -> Outcome:
        out.status, out.stage, out.message = "failed", stage, message
        marker.parent.mkdir(parents=True, exist_ok=True)
        marker.write_text(json.dumps({"stage": stage, "message": message, "time": time.time()}, indent=1))
        log(f"{preset} seed {seed}: {stage} FAILED: {message}")
        return out

    if (run_dir / "summary.json").is_file():
        log(f"{preset} seed {seed}: trained already ({run_dir}/summary.json)")
    else:
        args = train_args(preset, seed, run_dir)
        log(f"{preset} seed {seed}: {quote(args)}")
        rc, secs = _step(args, logs / f"{preset}-seed{seed}-train.log")
        out.seconds["train_wall"] = secs
        if rc != 0 or not (run_dir / "summary.json").is_file():
            log_path = logs / f"{preset}-seed{seed}-train.log"
            return fail("train", f"exit {rc} after {secs:.0f} s; {log_path}: {_tail(log_path)}")
        log(f"{preset} seed {seed}: trained in {secs:.0f} s wall")
    try:
        dtde = is_dtde(run_dir)
    except Exception as err:  # noqa: BLE001 - any unreadable config is reported as the failure
        return fail("eval", f"cannot read {run_dir}/.hydra/config.yaml: {err}")
    if eval_done(run_dir, dtde):
        log(f"{preset} seed {seed}: evaluated already")
        return out
    args = eval_args(run_dir)
    log(f"{preset} seed {seed}: {quote(args)}")
    log_path = logs / f"{preset}-seed{seed}-eval.log"
    rc, secs = _step(args, log_path)
    out.seconds["eval_wall"] = secs
    if rc != 0 or not (run_dir / "eval" / "eval.json").is_file():
        return fail("eval", f"exit {rc} after {secs:.0f} s; {log_path}: {_tail(log_path)}")
    log(f"{preset} seed {seed}: evaluated in {secs:.0f} s wall")
    marker.unlink(missing_ok=True)  # a retried chain that succeeded
    return out


def cmd_run(ns: argparse.Namespace) -> int:
    root = Path(ns.root)
    root.mkdir(parents=True, exist_ok=True)
    deadline = time.time() + 60 * ns.stop_after if ns.stop_after else None
    jobs = [(p, s) for p in ns.presets for s in ns.seeds]
    left = {p: len(ns.seeds) for p in ns.presets}
    outcomes: list[Outcome] = []
    lock = threading.Lock()

    def one(job: tuple[str, int]) -> Outcome:
        o = chain(job[0], job[1], root, ns.retry_failed, deadline)
        with lock:
            outcomes.append(o)
            left[o.preset] -= 1
            if left[o.preset] == 0 and ns.table_out:
                try:
                    write_table(root, Path(ns.table_out), None)
                    log(f"{o.preset}: all seeds done; wrote {ns.table_out}")
                except Exception as err:  # noqa: BLE001 - the table must not stop the runs
                    log(f"table failed: {err!r}")
        return o

    with ThreadPoolExecutor(max_workers=ns.jobs) as pool:
        list(pool.map(one, jobs))
    bad = [o for o in outcomes if o.status != "ok"]
    log(f"done: {len(outcomes) - len(bad)} ok, {len(bad)} not ok")
    for o in sorted(bad, key=lambda o: (ns.presets.index(o.preset), o.seed)):
        log(f"  {o.preset} seed {o.seed}: {o.status} {o.stage} {o.message}")
    return 1 if any(o.status in ("failed", "skipped-failed") for o in bad) else 0


# ------------------------------------------------------------------------------------------------- table


def read_json(path: Path) -> Any:
    return json.loads(path.read_text())


def read_timings(path: Path) -> dict[str, float]:
    """Sums over ``timings.csv``'s rows of each numeric column."""
    sums: dict[str, float] = {}
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            for key, value in row.items():
                try:
                    sums[key] = sums.get(key, 0.0) + float(value)
                except (TypeError, ValueError):
                    pass
    return sums


@dataclass
class Run:
    """What the table shows of one run directory ``ROOT/PRESET/seedS``."""

    preset: str
    path: Path
    seed: int | None = None
    train_command: str = ""
    eval_command: str = ""
    training_s: float | None = None  # sum of timings.csv's train + collect + eval seconds
    wall_s: float | None = None  # sum of timings.csv's wall seconds
    iterations: int = 0
    commit: str = ""  # summary.json's git_commit (HEAD as training started), "+" if tracked files were modified
    eval: dict[str, Any] | None = None
    problems: list[str] = field(default_factory=list)


def load_runs(root: Path) -> dict[str, list[Run]]:
    """Every ``ROOT/PRESET/seed*`` directory, per preset (presets in the order first trained, then by seed)."""
    runs: dict[str, list[Run]] = {}

    def started(preset_dir: Path) -> tuple[float, str]:  # presets in the order they were first trained
        times = [p.stat().st_mtime for p in preset_dir.glob("seed*/.hydra/config.yaml")]
        return (min(times) if times else math.inf, preset_dir.name)

    dirs = [p for p in root.iterdir() if p.is_dir() and not p.name.startswith(("_", "."))]
    for preset_dir in sorted(dirs, key=started):
        for run_dir in sorted(preset_dir.glob("seed*"), key=lambda p: (len(p.name), p.name)):
            if not run_dir.is_dir():
                continue
            run = Run(preset_dir.name, run_dir)
            summary_path = run_dir / "summary.json"
            if summary_path.is_file():
                summary = read_json(summary_path)
                run.seed = summary.get("seed")
                run.train_command = str(summary.get("command", ""))
                if run.train_command and "hydra.run.dir=" not in run.train_command:
                    run.train_command += f" hydra.run.dir={run_dir}"  # summary.json's command omits Hydra's own
                run.iterations = int(summary.get("iteration", 0))
                run.commit = str(summary.get("git_commit") or "")[:7] + ("+" if summary.get("git_modified") else "")
            else:
                run.problems.append("no summary.json (training did not finish)")
            timings = run_dir / "timings.csv"
            if timings.is_file() and summary_path.is_file():  # an unfinished run's timings are partial
                sums = read_timings(timings)
                run.training_s = sum(sums.get(f"{k}_s", 0.0) for k in TIMED)
                run.wall_s = sums.get("wall_s")
            eval_path = run_dir / "eval" / "eval.json"
            if eval_path.is_file():
                run.eval = read_json(eval_path)
                run.eval_command = _relative(str(run.eval.get("command", "")))
                if summary_path.is_file() and run.eval.get("iteration") != run.iterations:
                    run.problems.append(
                        f"eval/eval.json is of iteration {run.eval.get('iteration')}, the run's last is "
                        f"{run.iterations}: evaluate it again"
                    )
            elif summary_path.is_file():
                run.problems.append("no eval/eval.json (not evaluated)")
            runs.setdefault(preset_dir.name, []).append(run)
    return runs


def _relative(command: str) -> str:
    """``command`` with this directory's absolute prefix removed from its paths (eval.json stores resolved ones)."""
    return command.replace(f"{Path.cwd().resolve()}/", "")


def failures(root: Path) -> list[str]:
    """The failure markers ``run`` left under ``ROOT/_status/``."""
    out = []
    for marker in sorted((root / "_status").glob("*.json")) if (root / "_status").is_dir() else []:
        doc = read_json(marker)
        out.append(f"`{marker.stem}`: {doc.get('stage')} failed: {doc.get('message')}")
    return out


def _mean(values: Sequence[float | None]) -> float | None:
    vals = [v for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


def _rounds_per_step(run_dir: Path) -> int | None:
    """``observation.rounds_per_step`` of the run's resolved config (``.hydra/config.yaml``), if it has one."""
    from omegaconf import OmegaConf

    path = run_dir / ".hydra" / "config.yaml"
    rounds = OmegaConf.load(path).get("observation", {}).get("rounds_per_step") if path.is_file() else None
    return None if rounds is None else int(rounds)


@dataclass
class Figures:
    """Per N, the figures of one policy (the run's or a baseline's), in the task's own units."""

    mean: float | None = None  # final nn_dist_mean, mean over seeds
    min: float | None = None  # final nn_dist_min, mean over seeds
    collisions: float | None = None  # collision_fraction, mean over the episode's steps 1..steps and the seeds
    leader_start: float | None = None  # leader_distance_mean at step 0, mean over seeds
    leader_end: float | None = None  # ... at the last step


def policy_figures(doc: dict[str, Any]) -> dict[str, Figures]:
    """The run's own policy per N (``summary`` for the finals, ``results[].series`` for the episode figures)."""
    out: dict[str, Figures] = {}
    for n, summ in doc["summary"].items():
        series = [r["series"] for r in doc["results"] if str(r["n_agents"]) == n]
        fig = Figures(summ["nn_dist_mean"]["mean"], summ["nn_dist_min"]["mean"])
        if series and "collision_fraction" in series[0]:
            fig.collisions = _mean([_mean(s["collision_fraction"][1:]) for s in series])
        if "leader_distance_mean" in summ:
            fig.leader_end = summ["leader_distance_mean"]["mean"]
            fig.leader_start = _mean([s["leader_distance_mean"][0] for s in series])
        out[n] = fig
    return out


def baseline_figures(doc: dict[str, Any], name: str) -> dict[str, Figures] | None:
    """A baseline's figures per N (its ``summary`` and per-step ``mean_series`` over seeds), None if absent."""
    base = doc.get("baselines", {}).get(name)
    if not base:
        return None
    out: dict[str, Figures] = {}
    for n, summ in base["summary"].items():
        ser = base.get("mean_series", {}).get(n, {})
        fig = Figures(summ["nn_dist_mean"]["mean"], summ["nn_dist_min"]["mean"])
        if "collision_fraction" in ser:
            fig.collisions = _mean(ser["collision_fraction"]["mean"][1:])
        if "leader_distance_mean" in summ:
            fig.leader_end = summ["leader_distance_mean"]["mean"]
            fig.leader_start = ser["leader_distance_mean"]["mean"][0] if "leader_distance_mean" in ser else None
        out[n] = fig
    return out


def _f(x: float | None, digits: int = 2) -> str:
    return "—" if x is None else f"{x:.{digits}f}"


def _d(fig: Figures | None, delta: float) -> str:
    if fig is None or fig.mean is None:
        return "—"
    return f"{fig.mean / delta:.2f} / {fig.min / delta:.2f}δ"


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.2f}%"


def _leader(fig: Figures | None) -> str:
    if fig is None or fig.leader_end is None:
        return "—"
    if not fig.leader_start:
        return f"→ {fig.leader_end:.2f}"
    change = (fig.leader_end - fig.leader_start) / fig.leader_start
    return f"{fig.leader_start:.2f} → {fig.leader_end:.2f} ({100 * change:+.0f}%)"


def cut(fig: Figures) -> float | None:
    """The share by which the leader distance fell from step 0 to the last step (0.6 = cut by 60%)."""
    if fig.leader_end is None or not fig.leader_start:
        return None
    return (fig.leader_start - fig.leader_end) / fig.leader_start


def bar(figs: dict[str, Figures], delta: float, task: str, heuristic: dict[str, Figures] | None = None) -> str:
    """The bar of issue 36 over every N evaluated: ``met`` or ``**missed**: <what>``.

    Every task: collisions (episode mean of ``collision_fraction``) <= 1%. Flocking: mean <= 1.8 delta,
    min >= 0.8 delta, and the means over N within 20% of each other. Leader: the distance cut by at least the
    original's share (:data:`ORIGINAL_LEADER_CUT`, at the nearest N it reports) and the heuristic's, same layouts.
    """
    if not figs or any(f.mean is None for f in figs.values()):
        return "—"
    misses = [f"collisions {_pct(f.collisions)} at N={n}" for n, f in figs.items() if (f.collisions or 0) > BAR_COLL]
    if task == "flocking":
        means = {n: f.mean / delta for n, f in figs.items()}
        misses += [f"mean {m:.2f}δ at N={n}" for n, m in means.items() if m > AIM_MEAN]
        misses += [f"min {f.min / delta:.2f}δ at N={n}" for n, f in figs.items() if f.min / delta < BAR_MIN]
        spread = max(means.values()) / min(means.values()) - 1
        if spread > BAR_SPREAD:
            misses.append(f"spread over N {100 * spread:.0f}%")
    elif task.startswith("leader"):
        for n, f in figs.items():
            got = cut(f)
            orig = ORIGINAL_LEADER_CUT[min(ORIGINAL_LEADER_CUT, key=lambda m: abs(m - int(n)))]
            heur = cut(heuristic[n]) if heuristic and n in heuristic else None
            need = max(orig, heur if heur is not None else orig)
            if got is None or got < need:
                misses.append(f"cut {_f(None if got is None else 100 * got, 0)}% < {100 * need:.0f}% at N={n}")
    else:
        return "—" if not misses else "**missed**: " + ", ".join(misses)
    return "met" if not misses else "**missed**: " + ", ".join(misses)


def _cells(
    figs: dict[str, Figures] | None, delta: float, task: str, heuristic: dict[str, Figures] | None = None
) -> list[str]:
    figs = figs or {}
    ns = [str(n) for n in EVAL_N] if all(str(n) in figs for n in EVAL_N) or not figs else sorted(figs, key=int)
    d_cells = [_d(figs.get(n), delta) for n in ns[:3]] + ["—"] * (3 - len(ns[:3]))
    if len(ns) == 1 and ns[0] not in {str(n) for n in EVAL_N}:
        d_cells = [f"{_d(figs[ns[0]], delta)} (N={ns[0]})", "—", "—"]
    coll = " / ".join(_pct(figs[n].collisions) for n in ns) if figs else "—"
    lead = " / ".join(_leader(figs[n]) for n in ns) if figs and task.startswith("leader") else "—"
    return [*d_cells, coll, lead, bar(figs, delta, task, heuristic)]


def _row(cells: Sequence[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _range(values: Sequence[float], digits: int = 2) -> str:
    if not values:
        return "—"
    lo, hi = f"{min(values):.{digits}f}", f"{max(values):.{digits}f}"
    return lo if lo == hi else f"{lo}–{hi}"


def ts_of(runs: Sequence[Run]) -> list[float]:
    """The training seconds of the evaluated runs."""
    return [r.training_s for r in runs if r.training_s is not None and r.eval is not None]


def summary_row(
    label: str,
    seeds: Sequence[str],
    ts: Sequence[float],
    per_seed: Sequence[dict[str, Figures]],
    delta: float,
    task: str,
    heuristics: Sequence[dict[str, Figures] | None] = (),
) -> str:
    """One line of the summary block: ranges over seeds of the per-N figures; the bar met, or the seeds missing it."""
    ns = sorted({n for f in per_seed for n in f}, key=int)
    means = " / ".join(_range([f[n].mean / delta for f in per_seed if n in f]) for n in ns) or "—"
    if ns and ns != [str(n) for n in EVAL_N]:
        means += f" (N={'/'.join(ns)} only)"
    mins = [f[n].min / delta for f in per_seed for n in f]
    colls = [f[n].collisions for f in per_seed for n in f if f[n].collisions is not None]
    cuts = "—"
    if task.startswith("leader"):
        per_n = {n: [100 * c for f in per_seed if n in f and (c := cut(f[n])) is not None] for n in ns}
        cuts = " / ".join(_range(per_n[n], 0) + "%" for n in ns)
    verdicts = [bar(f, delta, task, heuristics[i] if i < len(heuristics) else None) for i, f in enumerate(per_seed)]
    missed = [s for s, v in zip(seeds, verdicts, strict=False) if v.startswith("**missed")]
    if all(v == "—" for v in verdicts):
        verdict = "—"
    elif missed or any(v.startswith("**missed") for v in verdicts):
        verdict = f"**missed** (seed {', '.join(missed)})" if missed else "**missed**"
    else:
        verdict = "met"
    cells = [label, ",".join(seeds) or "—", _range(ts, 1), means]
    cells += [f"{min(mins):.2f}δ" if mins else "—", f"{100 * max(colls):.2f}%" if colls else "—", cuts]
    return _row([*cells, verdict])


#: The presets' YAML files (this checkout's).
EXPERIMENTS = Path(__file__).resolve().parent.parent / "conf" / "experiment"


def preset_description(preset: str) -> str:
    """The header comment of ``conf/experiment/PRESET.yaml`` (its ``#`` lines before the first key), one line."""
    path = EXPERIMENTS / f"{preset}.yaml"
    if not path.is_file():
        return ""
    lines = []
    for line in path.read_text().splitlines():
        if not line.startswith("#"):
            break
        if not line.startswith("# @package"):
            lines.append(line.lstrip("#").strip())
    return " ".join(lines)


def _world(doc: dict[str, Any] | None) -> str:
    """`` under kill_fraction=0.2 kill_step=50`` where the evaluation world was perturbed (scarlib-eval options)."""
    pert = (doc or {}).get("perturbation") or {}
    shown = [f"{k}={v}" for k, v in pert.items() if k not in ("step", "main_metric", "reference")]
    return f" under {' '.join(shown)}" if shown else ""


def render(root: Path, runs: dict[str, list[Run]], argv_table: str) -> tuple[str, str]:
    """``(document, summary block)`` of the runs."""
    head = [
        "preset",
        "training seed",
        "training s (wall s)",
        "commit",
        "N=50 mean / min `d_i`",
        "N=100",
        "N=200",
        "collisions N=50 / 100 / 200",
        "leader distance step 0 → 100 (change), N=50 / 100 / 200",
        "bar (issue 36)",
    ]
    rows = [_row(head), _row(["---"] * len(head))]
    block = [
        BEGIN,
        f"Generated by `{argv_table}` from `{root}`. Thesis protocol (greedy, 100 steps, 16 layouts per N);",
        "`d_i` in δ at the last step; ranges over training seeds; collisions: episode mean of `collision_fraction`.",
        "",
        "| preset | seeds done | training s | mean `d_i` N=50 / 100 / 200 | min `d_i` (lowest) | collisions (max) "
        "| leader-distance cut N=50 / 100 / 200 | bar |",
        "|---|---|---|---|---|---|---|---|",
    ]
    commands: list[str] = []
    heur_rows: dict[tuple[str, str], tuple[int, str]] = {}
    heuristics: dict[str, str] = {}
    problems: list[str] = []
    for preset, preset_runs in runs.items():
        done = [r for r in preset_runs if r.eval is not None]
        task = str(done[0].eval["task"]) if done else ""
        delta = float(done[0].eval["delta"]) if done else 1.0
        per_seed: list[dict[str, Figures]] = []
        per_seed_heur: list[dict[str, Figures] | None] = []
        for run in preset_runs:
            problems += [f"`{run.path}`: {p}" for p in run.problems]
            t = "—" if run.training_s is None else f"{run.training_s:.1f} ({_f(run.wall_s, 1)})"
            if run.train_command:
                commands.append(run.train_command)
            if run.eval is None:
                seed = str(run.seed) if run.seed is not None else run.path.name.removeprefix("seed")
                state = "not evaluated" if run.seed is not None else "not finished"
                rows.append(_row([f"`{preset}`", seed, t, run.commit or "—", state, *["—"] * (len(head) - 5)]))
                continue
            commands.append(run.eval_command)
            figs = policy_figures(run.eval)
            per_seed.append(figs)
            per_seed_heur.append(baseline_figures(run.eval, "heuristic"))
            cells = _cells(figs, delta, task, per_seed_heur[-1])
            rows.append(_row([f"`{preset}`{_world(run.eval)}", str(run.seed), t, run.commit or "—", *cells]))
        heur = None
        if done:
            heur = baseline_figures(done[0].eval, "heuristic")
            others = [baseline_figures(r.eval, "heuristic") for r in done[1:]]
            same = all(_cells(o, delta, task) == _cells(heur, delta, task) for o in others)
            desc = done[0].eval.get("baselines", {}).get("heuristic", {}).get("description", "")
            label = f"heuristic (`{preset}`'s task `{task}`)"
            if desc:
                heuristics[task] = desc
            if heur is None:
                rows.append(_row([label, "—", "—", "—", *["—"] * (len(head) - 4)]))
            else:
                note = "" if same else f" (seed {done[0].seed}'s evaluation; the seeds' layouts differ)"
                rows.append(_row([label + note, "—", "—", "—", *_cells(heur, delta, task)]))
        if done:
            block.append(
                summary_row(
                    f"`{preset}`{_world(done[0].eval)}",
                    [str(r.seed) for r in done],
                    ts_of(preset_runs),
                    per_seed,
                    delta,
                    task,
                    per_seed_heur,
                )
            )
            # the heuristic acts on the observation, as the program computes it (its rounds per step)
            seen = (task, str(done[0].eval.get("observation", "")), _rounds_per_step(done[0].path))
            if heur is not None and len(heur) > heur_rows.get(seen, (0, ""))[0]:  # the one at the most N
                rounds = f", {seen[2]} round{'s' * (seen[2] != 1)} per step" if seen[2] else ""
                label = f"heuristic (`{task}`, observation `{seen[1]}`{rounds}){_world(done[0].eval)}"
                heur_rows[seen] = (len(heur), summary_row(label, [], [], [heur], delta, task))
        else:
            block.append(_row([f"`{preset}`", "none", *["—"] * 6]))
    block += [row for _, row in heur_rows.values()]
    block.append(END)
    described = [(preset, d) for preset in runs if (d := preset_description(preset))]
    presets = ["What each preset is (its YAML's header comment):", ""] if described else []
    presets += [f"- `{preset}`: {d}" for preset, d in described]
    fails = failures(root)
    doc = [
        "# Results: presets x training seeds (generated)",
        "",
        "Generated by `scripts/results.py` from the run directories' own files; no figure is typed by hand.",
        "Edit the script, not this file. Per run: `summary.json` (seed, command), `timings.csv` (training s = sum of",
        "`train_s` + `collect_s` + `eval_s` over iterations; wall s = sum of `wall_s`), `eval/eval.json` (figures).",
        "The commit column is `summary.json`'s `git_commit`: the checkout's HEAD as the training started (`+`: with",
        "uncommitted changes to tracked files, `git_modified`). A run older than `git_modified` names HEAD at its end.",
        "",
        "Protocol (thesis 6.1): greedy policy, 100 steps, 16 layouts per N (`env_seed=0`), N = 50 / 100 / 200 (a DTDE",
        "policy at its own N only). `d_i` = an agent's mean distance to its 5 nearest neighbours; mean / min = the",
        "final step's mean and minimum over agents, each averaged over the 16 layouts, in units of the task's δ",
        "(`eval.json`'s `delta`). Collisions = `collision_fraction` (the fraction of agents whose nearest neighbour",
        "is closer than δ/2) averaged over the episode's steps 1..100 and the layouts. Leader task:",
        "`leader_distance_mean` (the followers' mean distance to the leader) at step 0 → step 100 and its relative",
        "change. The bar: collisions ≤ 1% at every N; flocking: mean ≤ 1.8δ and min ≥ 0.8δ at every N, the means",
        "over N within 20%; leader: the distance cut at every N by at least the original's share (41% / 24% / 17%",
        "at N = 50 / 98 / 200, thesis 6.2) and the heuristic's on the same layouts. A DTDE row has one N only.",
        "The heuristic row is the `heuristic` baseline of the task (`Task.heuristic_actions`) in the same",
        "`eval.json`, on the same layouts.",
        "Runs train with one thread each (`threads=1`), `--jobs` at a time, on whatever else the machine runs: the",
        "training seconds are that run's own (timings.csv) under that load and compare only loosely between rows.",
        "",
        "## Summary",
        "",
        *block,
        "",
        *presets,
        "",
        "## Runs",
        "",
        *rows,
        "",
        *[f"Heuristic of task `{t}`: {d}" for t, d in heuristics.items()],
        "",
    ]
    if fails or problems:
        doc += ["## Failures and missing runs", ""]
        doc += [f"- {p}" for p in fails + problems]
        doc.append("")
    if all((EXPERIMENTS / f"{preset}.yaml").is_file() for preset in runs):
        again = [
            "Regenerate everything (training skips run directories that have `summary.json`):",
            "",
            "```sh",
            f"python scripts/results.py run {' '.join(runs)} --seeds 0 1 2 --jobs 2 --root {root}",
            argv_table,
            "```",
        ]
    else:  # directories named for a variant, not a preset: their own commands below train them
        again = ["Train and evaluate each run with its own commands below, then:", "", "```sh", argv_table, "```"]
    doc += [
        "## Commands",
        "",
        *again,
        "",
        "Each run's own commands (`summary.json`'s and `eval.json`'s `command`):",
        "",
        "```sh",
        *commands,
        "```",
        "",
    ]
    return "\n".join(doc), "\n".join(block)


def replace_block(path: Path, block: str) -> bool:
    """Replace the text between the markers (inclusive) in ``path``; False (file untouched) without them."""
    text = path.read_text()
    start, end = text.find(BEGIN), text.find(END)
    if start < 0 or end < start:
        return False
    path.write_text(text[:start] + block + text[end + len(END) :])
    return True


def write_table(root: Path, out: Path, readme: Path | None) -> str:
    """Write the table of ``root``'s runs to ``out`` (and its summary block into ``readme``); returns the text."""
    argv = f"python scripts/results.py table --root {root} --out {out}"
    text, block = render(root, load_runs(root), argv)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    if readme is not None:
        if replace_block(readme, block):
            log(f"replaced the results block in {readme}")
        else:
            log(f"{readme} has no {BEGIN} ... {END} markers; left unchanged")
    return text


def cmd_table(ns: argparse.Namespace) -> int:
    write_table(Path(ns.root), Path(ns.out), Path(ns.readme) if ns.readme else None)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="train and evaluate presets x seeds")
    run.add_argument("presets", nargs="+", metavar="PRESET", help="experiment presets (conf/experiment/*.yaml)")
    run.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2], help="training seeds (default 0 1 2)")
    run.add_argument("--jobs", type=int, default=2, help="train->eval chains at once (default 2)")
    run.add_argument("--root", default="outputs/results", help="run directories: ROOT/PRESET/seedS")
    run.add_argument("--stop-after", type=float, default=None, metavar="MIN", help="start no chain after MIN min")
    run.add_argument("--retry-failed", action="store_true", help="run again the chains that failed before")
    run.add_argument("--table-out", default=None, help="rewrite this table each time a preset's seeds are done")
    run.set_defaults(func=cmd_run)
    table = sub.add_parser("table", help="write the markdown table of the run directories")
    table.add_argument("--root", default="outputs/results")
    table.add_argument("--out", default="docs/results.md")
    table.add_argument("--readme", default=None, help="also replace the results block between markers there")
    table.set_defaults(func=cmd_table)
    ns = parser.parse_args(argv)
    if getattr(ns, "jobs", 1) < 1:
        parser.error("--jobs must be >= 1")
    return int(ns.func(ns))


if __name__ == "__main__":
    sys.exit(main())
