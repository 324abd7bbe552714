"""Same as ``scarlib-bench``, runnable from a checkout: ``python scripts/bench.py ...``."""

from scarlib.cli import bench

if __name__ == "__main__":
    bench()
