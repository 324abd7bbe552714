"""The field's aggregate statistics (Agarwal et al., "Deep RL at the Edge of the Statistical Precipice",
NeurIPS 2021), computed with their library, `rliable <https://github.com/google-research/rliable>`_:

- **IQM**, the interquartile mean: ``rliable.metrics.aggregate_iqm``, i.e.
  ``scipy.stats.trim_mean(scores, 0.25, axis=None)`` — the mean of the scores left after cutting
  ``floor(0.25·n)`` from each end of the sorted ``n`` scores (for 3 seeds nothing is cut: the mean);
- **stratified bootstrap CIs** (percentile method): ``rliable.library.get_interval_estimates``, resampling
  runs with replacement within each task;
- **probability of improvement** ``P(X > Y)`` (ties count ½, the Mann–Whitney U statistic over
  ``n_x·n_y``), averaged over tasks: ``rliable.metrics.probability_of_improvement``, with its CI from
  ``StratifiedIndependentBootstrap`` (X and Y resampled independently);
- **performance profiles**, the fraction of runs scoring above τ, with CIs:
  ``rliable.library.create_performance_profile``.

Scores are ``(num_runs, num_tasks)`` arrays. rliable draws its bootstrap indices from NumPy's *global*
generator; every function here seeds it (``seed``) and puts the caller's state back, so a report is the
same each time it is built.

rliable is optional for the rest of scarlib: :func:`available` says whether it imports (``pip install
rliable``).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

#: Bootstrap replications of the report (rliable's defaults: 50,000 for interval estimates, 2,000 for
#: profiles). With a handful of seeds per group there are few distinct resamples (10 for 3 seeds), and
#: 2,000 draws pin their percentiles down; it keeps a report within seconds on 2 cores.
REPS = 2000
SEED = 0
CONFIDENCE = 0.95


def available() -> tuple[bool, str]:
    """``(True, "")`` when rliable imports, else ``(False, why)``."""
    try:
        import rliable.library  # noqa: F401
        import rliable.metrics  # noqa: F401
    except Exception as err:  # noqa: BLE001 - ImportError, or a broken dependency (arch with pandas 3, ...)
        return False, f"{type(err).__name__}: {err}"
    return True, ""


@contextlib.contextmanager
def _seeded(seed: int) -> Iterator[None]:
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _matrix(scores: Sequence[float] | np.ndarray) -> np.ndarray:
    """A 1-D array of per-run scores is one task: ``(num_runs, 1)``."""
    a = np.asarray(scores, dtype=float)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] == 0:
        raise ValueError(f"scores must be (num_runs, num_tasks) with at least one run, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("scores must be finite")
    return a


def iqm(scores: Sequence[float] | np.ndarray) -> float:
    """Interquartile mean over all runs and tasks (``rliable.metrics.aggregate_iqm``)."""
    from rliable import metrics

    return float(metrics.aggregate_iqm(_matrix(scores)))


def _trim_mean_columns(x: np.ndarray) -> np.ndarray:
    """``scipy.stats.trim_mean(x, 0.25, axis=0)``: per column, the mean of the sorted values left after
    cutting ``int(0.25·n)`` from each end (scipy's ``lowercut``/``uppercut``)."""
    n = x.shape[0]
    cut = int(0.25 * n)
    return np.sort(x, axis=0)[cut : n - cut].mean(axis=0)


def interval_estimates(
    score_dict: Mapping[str, Sequence[float] | np.ndarray],
    reps: int = REPS,
    seed: int = SEED,
    confidence: float = CONFIDENCE,
) -> dict[str, dict[str, float]]:
    """Per key: ``iqm``, ``iqm_lo``, ``iqm_hi``, ``mean``, ``mean_lo``, ``mean_hi`` (stratified bootstrap,
    percentile CIs), and ``n`` (runs).

    Keys with one task and the same number of runs are bootstrapped together, each key a stratum of one
    ``(num_runs, num_keys)`` matrix (rliable's ``StratifiedBootstrap`` resamples the runs of each stratum
    independently, so each key's CI is that of its own bootstrap), with the IQM taken per column by the
    function ``aggregate_iqm`` calls (``scipy.stats.trim_mean(·, 0.25)``, as :func:`_trim_mean_columns`
    without scipy's per-call overhead): one resampling loop instead of one per key. The point estimates are
    ``rliable.metrics.aggregate_iqm`` / ``aggregate_mean`` of each key.
    """
    from rliable import library, metrics

    mats = {k: _matrix(v) for k, v in score_dict.items()}
    batches: dict[tuple[int, ...], list[str]] = {}
    for k, m in mats.items():
        batches.setdefault((m.shape[0],) if m.shape[1] == 1 else (m.shape[0], m.shape[1], id(m)), []).append(k)

    def per_column(x: np.ndarray) -> np.ndarray:
        return np.concatenate([_trim_mean_columns(x), np.mean(x, axis=0)])

    def whole(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x)])

    out: dict[str, dict[str, float]] = {}
    with _seeded(seed):
        for shape, keys in batches.items():
            if len(shape) == 1:
                stacked = np.concatenate([mats[k] for k in keys], axis=1)
                _, cis = library.get_interval_estimates(
                    {"batch": stacked}, per_column, reps=reps, confidence_interval_size=confidence
                )
                ci = cis["batch"]
                for j, k in enumerate(keys):
                    lo_iqm, hi_iqm = ci[0, j], ci[1, j]
                    lo_mean, hi_mean = ci[0, len(keys) + j], ci[1, len(keys) + j]
                    out[k] = _estimate(mats[k], lo_iqm, hi_iqm, lo_mean, hi_mean)
            else:
                (k,) = keys
                _, cis = library.get_interval_estimates(
                    {k: mats[k]}, whole, reps=reps, confidence_interval_size=confidence
                )
                ci = cis[k]
                out[k] = _estimate(mats[k], ci[0, 0], ci[1, 0], ci[0, 1], ci[1, 1])
    return {k: out[k] for k in mats}


def _estimate(m: np.ndarray, lo_iqm: float, hi_iqm: float, lo_mean: float, hi_mean: float) -> dict[str, float]:
    from rliable import metrics

    return {
        "iqm": float(metrics.aggregate_iqm(m)),
        "iqm_lo": float(lo_iqm),
        "iqm_hi": float(hi_iqm),
        "mean": float(metrics.aggregate_mean(m)),
        "mean_lo": float(lo_mean),
        "mean_hi": float(hi_mean),
        "n": int(m.shape[0]),
    }


def probability_of_improvement(
    x: Sequence[float] | np.ndarray,
    y: Sequence[float] | np.ndarray,
    reps: int = REPS,
    seed: int = SEED,
    confidence: float = CONFIDENCE,
) -> dict[str, float]:
    """``P(X > Y)`` (+ ½ P(X = Y)), averaged over tasks, with its bootstrap CI: ``{"p", "lo", "hi"}``."""
    from rliable import library, metrics

    mx, my = _matrix(x), _matrix(y)
    if mx.shape[1] != my.shape[1]:
        raise ValueError(f"X and Y must have the same tasks: {mx.shape[1]} != {my.shape[1]}")

    def func(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return np.array([metrics.probability_of_improvement(a, b)])

    with _seeded(seed):
        points, cis = library.get_interval_estimates(
            {"x,y": [mx, my]}, func, reps=reps, confidence_interval_size=confidence
        )
    return {"p": float(points["x,y"][0]), "lo": float(cis["x,y"][0, 0]), "hi": float(cis["x,y"][1, 0])}


def performance_profile(
    score_dict: Mapping[str, Sequence[float] | np.ndarray],
    taus: Sequence[float] | np.ndarray,
    reps: int = 2000,
    seed: int = SEED,
    confidence: float = CONFIDENCE,
) -> dict[str, dict[str, list[float]]]:
    """Per key: ``profile`` (fraction of runs × tasks with score > τ, for each τ), ``lo``, ``hi``."""
    from rliable import library

    mats = {k: _matrix(v) for k, v in score_dict.items()}
    taus = np.asarray(taus, dtype=float)
    with _seeded(seed):
        profiles, cis = library.create_performance_profile(mats, taus, reps=reps, confidence_interval_size=confidence)
    return {
        k: {
            "profile": [float(v) for v in profiles[k]],
            "lo": [float(v) for v in cis[k][0]],
            "hi": [float(v) for v in cis[k][1]],
        }
        for k in mats
    }


def taus_for(score_dict: Mapping[str, Any], num: int = 41) -> np.ndarray:
    """Thresholds spanning all the scores (a little beyond each end, so each profile starts at 1 and ends
    at 0)."""
    allv = np.concatenate([np.ravel(np.asarray(v, dtype=float)) for v in score_dict.values()])
    lo, hi = float(allv.min()), float(allv.max())
    pad = 0.05 * (hi - lo) if hi > lo else max(abs(lo) * 0.05, 1e-6)
    return np.linspace(lo - pad, hi + pad, num)
