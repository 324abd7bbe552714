"""The random baseline is a function of the evaluation's arguments, not of the process's RNG."""

from __future__ import annotations

import torch
from _cli import tiny_config

from scarlib.config.build import build_env
from scarlib.evaluate.rollout import baseline_rollouts


def _random(seed: int, process_seed: int) -> dict[str, torch.Tensor]:
    cfg = tiny_config()
    torch.manual_seed(process_seed)  # what a fresh process's generator would hold: anything
    make_env = lambda: build_env(cfg.task, cfg.observation, 3, seed=0)  # noqa: E731
    runs = baseline_rollouts(make_env, steps=8, heuristic=None, seed=seed)
    return runs["random"].series


def _same(x: torch.Tensor, y: torch.Tensor) -> bool:
    return bool(torch.equal(x.isnan(), y.isnan()) and torch.equal(x.nan_to_num(), y.nan_to_num()))  # row 0: NaN


def test_same_seed_same_random_baseline_whatever_the_global_generator_holds():
    a, b, other = _random(0, process_seed=1), _random(0, process_seed=2), _random(1, process_seed=1)
    assert a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    assert not all(_same(a[k], other[k]) for k in a)  # the seed does reach the actions


def test_the_global_generator_is_left_as_it_was():
    torch.manual_seed(5)
    expected = torch.rand(4)
    torch.manual_seed(5)
    _random(0, process_seed=5)
    assert torch.equal(torch.rand(4), expected)
