"""The module names to hand pdoc for the API reference (``make docs``): print them, space-separated.

pdoc walks a package's submodules by itself unless the package defines ``__all__``, which hides them; so a
module is named here when its parent package has ``__all__`` (or it is a top package), and left to pdoc
otherwise, so that no page is generated twice. Private modules (``_name``) are left out.
"""

from __future__ import annotations

import importlib
import pkgutil

TOPS = ("scarlib", "scarlib.tasks", "scarlib.algorithms")  # tasks/ and algorithms/ install under scarlib


def modules() -> list[str]:
    names = set(TOPS)
    for top in TOPS:
        for info in pkgutil.walk_packages(importlib.import_module(top).__path__, top + "."):
            parent, _, leaf = info.name.rpartition(".")
            if not leaf.startswith("_") and hasattr(importlib.import_module(parent), "__all__"):
                names.add(info.name)
    return sorted(names)


if __name__ == "__main__":
    print(" ".join(modules()))
