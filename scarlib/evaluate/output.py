"""An evaluation's outputs: written under a staging directory, then moved into place as a whole (:func:`commit`)."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


class EvalCommitError(OSError):
    """Moving a finished evaluation into place failed and could not be fully undone; the message says where
    the previous evaluation's files are."""


def json_float(x: float) -> float | None:
    return float(x) if math.isfinite(float(x)) else None


def listify(values: np.ndarray) -> list[float | None]:
    return [json_float(v) for v in values.tolist()]


def write(stage: Path, out: dict[str, Any], mean_series: dict[str, Any], render: bool, record: bool) -> None:
    """The writers of an evaluation, under ``stage``: per-N plots, renders of the recordings, ``eval.json``."""
    from scarlib.report.plots import plot_eval

    eval_dir = stage / "eval"
    eval_dir.mkdir(parents=True, exist_ok=True)
    out["plots"] = [str(p.relative_to(stage)) for p in plot_eval(out, mean_series, eval_dir)]
    if render and record:
        from scarlib.logging.render import render_recording

        out["renders"] = {}
        for n_key, rec in out["recordings"].items():
            paths = render_recording(stage / rec, eval_dir, env=0)
            out["renders"][n_key] = {k: str(Path(p).relative_to(stage)) for k, p in paths.items()}
    elif render:
        out["notes"].append("render=true needs record=true (renders are made from the recordings); skipped")
    (eval_dir / "eval.json").write_text(json.dumps(out, indent=1, allow_nan=False))


def commit(stage: Path, run_dir: Path, recording_names: Sequence[str]) -> None:
    """Move a finished evaluation from ``stage`` into ``run_dir``, keeping the previous one until then.

    The previous ``eval/`` and the recordings about to be replaced are first moved into ``stage/previous``;
    then the new recordings and the new ``eval/`` are renamed into place (renames within one file system).
    If any step fails, every move is undone. Only a kill in the middle of these few renames can leave
    ``eval/`` missing, and then the previous evaluation is still whole in ``stage/previous``.
    """
    backup = stage / "previous"
    (backup / "recordings").mkdir(parents=True)
    recordings = run_dir / "recordings"
    made_recordings = False
    moves: list[tuple[Path, Path]] = []

    def move(src: Path, dst: Path) -> None:
        os.rename(src, dst)
        moves.append((src, dst))

    try:
        if recording_names and not recordings.is_dir():
            recordings.mkdir()
            made_recordings = True
        if (run_dir / "eval").exists():
            move(run_dir / "eval", backup / "eval")
        for name in recording_names:
            if (recordings / name).exists():
                move(recordings / name, backup / "recordings" / name)
            move(stage / "recordings" / name, recordings / name)
        move(stage / "eval", run_dir / "eval")
    except BaseException as err:
        stuck = []
        for src, dst in reversed(moves):
            try:
                os.rename(dst, src)
            except OSError:
                stuck.append(f"{dst} (belongs at {src})")
        if made_recordings:
            try:
                recordings.rmdir()
            except OSError:
                pass
        if stuck:
            raise EvalCommitError(
                f"writing the evaluation failed ({err}) and could not be fully undone; nothing was deleted: "
                f"move back by hand {'; '.join(stuck)}"
            ) from err
        raise


def mean_std_series(series: dict[str, np.ndarray]) -> dict[str, dict[str, list[float | None]]]:
    """Per metric: mean and std over seeds of each step (for plots)."""
    out = {}
    for k, v in series.items():
        std = np.std(v, axis=1, ddof=1) if v.shape[1] > 1 else np.zeros(v.shape[0])
        out[k] = {"mean": listify(np.mean(v, axis=1)), "std": listify(std)}
    return out
