"""The ``>>>`` examples in the docstrings of ``scarlib.aggregate`` run and show what they print."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest
import torch

import scarlib.aggregate

#: Internal modules with no public API of their own, hence no examples.
WITHOUT_EXAMPLES = {"scarlib.aggregate.kdtree"}
#: The package and each of its modules (a new module's examples are run without being listed here).
ALL = ["scarlib.aggregate", *(f"scarlib.aggregate.{m.name}" for m in pkgutil.iter_modules(scarlib.aggregate.__path__))]
MODULES = [m for m in ALL if m not in WITHOUT_EXAMPLES]


def _examples(name: str) -> int:
    return sum(len(t.examples) for t in doctest.DocTestFinder().find(importlib.import_module(name)))


def test_every_module_but_the_internal_ones_has_examples():
    assert {name for name in ALL if _examples(name) == 0} == WITHOUT_EXAMPLES


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    report: list[str] = []
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE)
    torch.manual_seed(0)
    globs = {**vars(scarlib.aggregate), **vars(module)}  # examples speak the package's vocabulary
    for test in doctest.DocTestFinder().find(module, globs=globs):  # the objects defined in this module
        runner.run(test, out=report.append)
    assert runner.tries > 0, f"{name} has no examples"
    assert runner.failures == 0, "".join(report)
