"""Same as ``scarlib-eval``, runnable from a checkout: ``python scripts/eval.py ...``."""

from scarlib.cli import evaluate

if __name__ == "__main__":
    evaluate()
