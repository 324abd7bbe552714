"""The lock (``constraints.txt``): it pins every installed distribution that pyproject's requirements reach
(directly or through other packages, with every extra), each pin satisfies the ranges of pyproject and of the
packages that require it, and it keeps the tested torch / TorchRL / tensordict stack."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest
from packaging.specifiers import SpecifierSet
from packaging.utils import canonicalize_name

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("write_lock", ROOT / "scripts" / "write_lock.py")
assert _spec and _spec.loader
lock = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(lock)
SELF, STACK = lock.SELF, lock.STACK
read_lock, requirement_closure, pyproject_requirements = (
    lock.read_lock,
    lock.requirement_closure,
    lock.pyproject_requirements,
)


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
