"""The ``>>>`` examples in the docstrings of ``scarlib.aggregate`` run and show what they print."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest
import torch

import scarlib.aggregate

#: The package and each of its modules (a new module's examples are run without being listed here).
MODULES = [
    "scarlib.aggregate",
    *(f"scarlib.aggregate.{m.name}" for m in pkgutil.iter_modules(scarlib.aggregate.__path__)),
]


def test_the_package_has_examples():
    finder = doctest.DocTestFinder()
    counts = {name: sum(len(t.examples) for t in finder.find(importlib.import_module(name))) for name in MODULES}
    assert counts["scarlib.aggregate"] > 0 and counts["scarlib.aggregate.primitives"] > 0, counts


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    report: list[str] = []
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE)
    torch.manual_seed(0)
    for test in doctest.DocTestFinder().find(module):  # the objects defined in this module, not its imports
        runner.run(test, out=report.append)
    assert runner.failures == 0, "".join(report)
