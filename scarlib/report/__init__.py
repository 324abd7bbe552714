"""Evaluation plots and reproducibility reports (``scarlib-report``).

Example::

    from scarlib.report import build_report
    build_report("outputs/multirun/2026-01-01/12-00-00")   # writes report.md, report.json, marl_eval.json
"""

from scarlib.report.write import build_report

__all__ = ["build_report"]
