"""The install: pyproject.toml declares ranges, ``constraints.txt`` pins every distribution they pull in.

``constraints.txt`` is the lock that ``make`` and CI install with (``pip install -c constraints.txt -e '.[dev]'``).
These tests check that it pins every installed distribution that pyproject's requirements reach (directly or
through other packages, with every extra), that each pin satisfies the ranges of pyproject and of the packages
that require it, and that it keeps the tested torch / TorchRL / tensordict stack.

Regenerate the lock from a working environment with ``make lock`` (runs this file as a script).
"""

from __future__ import annotations

import importlib.metadata as metadata
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet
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


# -- tests ----------------------------------------------------------------------------------------------------
def test_lock_pins_every_installed_distribution_that_pyproject_requires():
    pins = read_lock()
    closure = requirement_closure()
    assert closure, "nothing of pyproject's requirements is installed"
    missing = sorted(n for n in closure if n not in pins)
    assert not missing, f"constraints.txt does not pin {missing}; run `make lock`"
    drifted = {n: (pins[n], v) for n, (v, _) in closure.items() if not SpecifierSet(f"=={pins[n]}").contains(v)}
    assert not drifted, f"installed versions differ from the lock (lock, installed): {drifted}"
    stale = sorted(set(pins) - set(closure))
    assert not stale, f"constraints.txt pins {stale}, which pyproject's requirements do not reach; run `make lock`"


def test_pins_satisfy_every_range():
    pins = read_lock()
    for group, reqs in pyproject_requirements().items():
        for req in reqs:
            name = canonicalize_name(req.name)
            if name == SELF:
                continue
            assert name in pins, f"{req} (pyproject {group or 'dependencies'}) has no pin"
            assert req.specifier.contains(pins[name], prereleases=True), f"pin {name}=={pins[name]} breaks {req}"
    for name, (_, why) in requirement_closure().items():  # the ranges other packages ask for
        for req in why:
            assert req.specifier.contains(pins[name], prereleases=True), f"pin {name}=={pins[name]} breaks {req}"


def test_pyproject_declares_ranges_with_lower_bounds():
    for group, reqs in pyproject_requirements().items():
        for req in reqs:
            if canonicalize_name(req.name) == SELF:
                continue
            ops = {s.operator for s in req.specifier}
            assert ">=" in ops, f"{req} ({group or 'dependencies'}): give a lower bound at the tested version"
            assert "==" not in ops, f"{req}: exact versions belong in constraints.txt, not pyproject.toml"


def test_lock_keeps_the_tested_stack():
    pins = read_lock()
    assert {name: pins[name] for name in STACK} == STACK
    dev = {canonicalize_name(r.name): r for r in pyproject_requirements()["dev"]}
    assert {"wandb", "mlflow", "docs", "distributed"} <= set(dev[SELF].extras)  # tests run every backend


@pytest.mark.slow
def test_documented_python_api_example_runs(tmp_path):
    """docs/python-api.md's worked example (train, extend, evaluate, roll out, report), from a fresh directory."""
    text = (ROOT / "docs" / "python-api.md").read_text()
    match = re.search(r"<!-- tested: notebook example -->\s*```python\n(.*?)```", text, re.S)
    assert match, "docs/python-api.md lost its worked example"
    code = "import torch; torch.set_num_threads(1)\n" + match.group(1)
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    run_dir = tmp_path / "outputs" / "notebook" / "tiny_seed0"
    assert (run_dir / "eval" / "eval.json").is_file() and (tmp_path / "outputs" / "notebook" / "report.md").is_file()
    assert out.stdout.strip().splitlines()[-1] == "1 group(s)"


if __name__ == "__main__":
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else LOCK
    out.write_text(lock_text())
    print(f"wrote {out} ({len(read_lock(out))} pins)")
