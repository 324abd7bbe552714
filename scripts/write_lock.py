"""The install: pyproject.toml declares ranges, ``constraints.txt`` pins every distribution they pull in.

``constraints.txt`` is the lock that ``make`` and CI install with (``pip install -c constraints.txt -e '.[dev]'``).
This script writes it from a working environment (``make lock``); ``tests/test_install.py`` checks it.
"""

from __future__ import annotations

import importlib.metadata as metadata
import sys
import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "constraints.txt"
SELF = "scarlib"
STACK = {"torch": "2.14.1", "torchrl": "0.14.1", "tensordict": "0.14.3"}


def pyproject_requirements() -> dict[str, list[Requirement]]:
    """``{"": dependencies, "<extra>": that extra's requirements}`` as written in pyproject.toml."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    groups = {"": [Requirement(r) for r in project["dependencies"]]}
    for extra, reqs in project.get("optional-dependencies", {}).items():
        groups[extra] = [Requirement(r) for r in reqs]
    return groups


def _applies(req: Requirement, extras: set[str]) -> bool:
    if req.marker is None:
        return True
    return any(req.marker.evaluate({"extra": extra}) for extra in (extras or {""}))


def requirement_closure() -> dict[str, tuple[str, list[Requirement]]]:
    """Every installed distribution that pyproject's requirements (all extras) reach, by canonical name:
    ``{name: (installed version, the requirements on it that led here)}``. Missing ones are left out."""
    groups = pyproject_requirements()
    todo: list[tuple[Requirement, set[str]]] = []
    for reqs in groups.values():
        todo += [(r, set()) for r in reqs]
    found: dict[str, tuple[str, list[Requirement]]] = {}
    expanded: set[tuple[str, str]] = set()
    while todo:
        req, context = todo.pop()
        if not _applies(req, context):
            continue
        name = canonicalize_name(req.name)
        if name == SELF:  # scarlib[distributed] inside the dev extra: its groups are already queued
            continue
        try:
            dist = metadata.distribution(req.name)
        except metadata.PackageNotFoundError:
            continue
        version, why = found.setdefault(name, (dist.version, []))
        why.append(req)
        for extra in {""} | set(req.extras):
            if (name, extra) in expanded:
                continue
            expanded.add((name, extra))
            todo += [(Requirement(r), {extra} if extra else set()) for r in dist.requires or []]
    return found


def read_lock(path: Path = LOCK) -> dict[str, str]:
    pins: dict[str, str] = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        req = Requirement(line)
        (spec,) = req.specifier
        assert spec.operator == "==", f"{line}: the lock pins exact versions only"
        pins[canonicalize_name(req.name)] = spec.version
    return pins


def lock_text() -> str:
    """The lock for the current environment (``make lock``)."""
    closure = requirement_closure()
    names = {canonicalize_name(n): metadata.distribution(n).metadata["Name"] for n in closure}
    lines = [f"{names[n]}=={closure[n][0]}" for n in sorted(closure)]
    header = [
        "# Exact versions of everything `pip install -e '.[dev]'` installs (all extras), as tested by CI on",
        "# CPython 3.11, Linux x86_64. Used as constraints: pip install -c constraints.txt -e '.[dev]'",
        "# (pins of packages a platform does not need, e.g. nvidia-* for a CPU-only torch, are simply unused).",
        "# Regenerate from a working environment: make lock",
    ]
    return "\n".join(header + lines) + "\n"


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else LOCK
    out.write_text(lock_text())
    print(f"wrote {out} ({len(read_lock(out))} pins)")
