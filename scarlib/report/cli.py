"""``scarlib-report path=PATH [out=PATH]``: a thin shell over :func:`scarlib.report.write.build_report`."""

from __future__ import annotations

import os
import sys
import traceback
from collections.abc import Sequence

from omegaconf import OmegaConf

USAGE = "usage: scarlib-report path=PATH [out=PATH]   (a run directory or a Hydra multirun directory)"
ALLOWED = ("path", "out")


def main(argv: Sequence[str]) -> int:
    if any(a in ("-h", "--help", "help") for a in argv):
        print(USAGE)
        return 0
    bad = [a for a in argv if "=" not in a or a.startswith("-")]
    if bad:
        print(
            f"error: arguments must be key=value (got {' '.join(bad)}); allowed keys: {', '.join(ALLOWED)}\n"
            f"{USAGE}",
            file=sys.stderr,
        )
        return 2
    try:
        args = OmegaConf.to_container(OmegaConf.from_dotlist(list(argv)))
    except Exception as err:  # noqa: BLE001
        print(f"error: cannot parse arguments: {err}", file=sys.stderr)
        return 2
    unknown = sorted(set(args) - set(ALLOWED))
    if unknown or not args.get("path"):
        msg = f"unknown key(s): {', '.join(unknown)}" if unknown else "path=PATH is required"
        print(f"error: {msg}; allowed keys: {', '.join(ALLOWED)}\n{USAGE}", file=sys.stderr)
        return 2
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
    for note in data.get("marl_eval_notes", []):
        print(f"note: marl_eval.json: {note}", file=sys.stderr)
    if not data.get("rliable", {}).get("available", True):
        print(f"warning: no IQM/bootstrap statistics: rliable does not import ({data['rliable']['reason']})",
              file=sys.stderr)
    out = args.get("out") or args["path"]
    print(f"wrote {out}/report.md, {out}/report.json, {out}/marl_eval.json")
    return 0
