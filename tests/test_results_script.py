"""scripts/results.py's bar (issue 36) on hand-built figures: every clause can fail on its own."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "results.py"
spec = importlib.util.spec_from_file_location("results_script", SCRIPT)
results = importlib.util.module_from_spec(spec)
sys.modules["results_script"] = results  # dataclasses look their module up
spec.loader.exec_module(results)
F = results.Figures
D = 0.2  # δ


def flock(means=(1.6, 1.7, 1.7), mins=(1.1, 1.1, 1.1), colls=(0.001, 0.002, 0.0)):
    return {str(n): F(m * D, lo * D, c) for n, m, lo, c in zip((50, 100, 200), means, mins, colls, strict=True)}


def test_flocking_bar_clauses():
    assert results.bar(flock(), D, "flocking") == "met"
    assert "mean 1.85δ at N=200" in results.bar(flock(means=(1.6, 1.7, 1.85)), D, "flocking")
    assert "min 0.70δ at N=50" in results.bar(flock(mins=(0.7, 1.0, 1.0)), D, "flocking")
    assert "collisions 1.50% at N=100" in results.bar(flock(colls=(0.0, 0.015, 0.0)), D, "flocking")
    # 1.45 -> 1.78: within 1.8δ everywhere, but 23% apart over N
    assert results.bar(flock(means=(1.45, 1.6, 1.78)), D, "flocking") == "**missed**: spread over N 23%"


def leader(starts=(5.0, 7.0, 11.0), ends=(1.9, 3.0, 6.5), colls=(0.0, 0.0, 0.0)):
    return {str(n): F(0.5, 0.3, c, s, e) for n, s, e, c in zip((50, 100, 200), starts, ends, colls, strict=True)}


def test_leader_bar_takes_the_larger_of_the_originals_and_the_heuristics_cut():
    heur = leader(ends=(2.0, 3.2, 6.8))  # cuts 60% / 54% / 38%, above the original's 41% / 24% / 17%
    assert results.bar(leader(), D, "leader", heur) == "met"  # 62% / 57% / 41%
    missed = results.bar(leader(ends=(2.1, 3.0, 6.5)), D, "leader", heur)  # 58% < 60% at N=50
    assert missed == "**missed**: cut 58% < 60% at N=50"
    # without a heuristic, the original's share at the nearest N it reports (98 for 100)
    assert results.bar(leader(ends=(2.9, 5.2, 9.0)), D, "leader", None) == "met"  # 42% / 26% / 18%
    assert "cut 23% < 24% at N=100" in results.bar(leader(ends=(2.9, 5.4, 9.0)), D, "leader", None)
    assert "collisions 2.00% at N=50" in results.bar(leader(colls=(0.02, 0, 0)), D, "leader", heur)


def test_original_leader_cuts_are_the_seed_notes_figures():
    assert results.ORIGINAL_LEADER_CUT[50] == pytest.approx((4.36 - 2.58) / 4.36)
    assert results.ORIGINAL_LEADER_CUT[98] == pytest.approx((8.12 - 6.17) / 8.12)
    assert results.ORIGINAL_LEADER_CUT[200] == pytest.approx((11.70 - 9.68) / 11.70)
