"""The body of ``scarlib-report`` (a Hydra app, :func:`scarlib.cli.report_main`) over
:func:`scarlib.report.write.build_report`."""

from __future__ import annotations

import os
import sys
import traceback

from omegaconf import DictConfig


def run(cfg: DictConfig) -> int:
    """Write the report of ``cfg.path`` into ``cfg.out`` (default: ``cfg.path``); returns the exit code."""
    args = {"path": cfg.path, "out": cfg.out}
    from scarlib.report.write import build_report

    try:
        data = build_report(str(args["path"]), args.get("out"))
    except (FileNotFoundError, ValueError) as err:
        if os.environ.get("SCARLIB_TRACEBACK"):
            traceback.print_exc()
        print(f"error: {err}", file=sys.stderr)
        return 2
    for run in data["left_out"]:
        print(f"warning: left out {run['run']} ({run['status']}: {run['reason']})", file=sys.stderr)
    for skipped in data["skipped_files"]:
        print(f"warning: skipped {skipped['file']}: {skipped['reason']}", file=sys.stderr)
    for dup in data.get("duplicate_seeds", []):
        print(
            f"warning: group {dup['group']}: seed {dup['seed']} in {1 + len(dup['left_out'])} runs, counted once "
            f"(kept {dup['kept']}; left out {', '.join(dup['left_out'])})",
            file=sys.stderr,
        )
    for note in data.get("marl_eval_notes", []):
        print(f"note: marl_eval.json: {note}", file=sys.stderr)
    if not data.get("rliable", {}).get("available", True):
        print(
            f"warning: no IQM/bootstrap statistics: rliable does not import ({data['rliable']['reason']})",
            file=sys.stderr,
        )
    out = args.get("out") or args["path"]
    print(f"wrote {out}/report.md, {out}/report.json, {out}/marl_eval.json")
    return 0
