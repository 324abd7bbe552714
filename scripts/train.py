"""Same as ``scarlib-train``, runnable from a checkout: ``python scripts/train.py [overrides]``."""

from scarlib.cli import train

if __name__ == "__main__":
    train()
