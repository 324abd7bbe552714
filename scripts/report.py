"""Same as ``scarlib-report``, runnable from a checkout: ``python scripts/report.py ...``."""

from scarlib.cli import report

if __name__ == "__main__":
    report()
