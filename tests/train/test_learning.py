"""A small, fast learning smoke test: DQN (ctde) beats a random policy on a small flocking instance.

Learning quality and speed proper are measured by ``scarlib-bench`` and the experiment presets.
"""

from __future__ import annotations

import pytest
from _cli import QUIET

from scarlib.config.build import build_env, compose_config
from scarlib.evaluate.rollout import RandomPolicy, rollout
from scarlib.train.trainer import Trainer

SMALL = [
    "task.n_agents=10",
    "task.episode_length=30",
    "trainer.num_envs=4",
    "trainer.frames_per_batch=120",
    "trainer.iterations=15",
    "trainer.eval_every=0",
    "trainer.checkpoint_every=0",
    "algorithm.updates_per_iteration=30",
    "algorithm.eps_anneal_iterations=8",
    *QUIET,
]


@pytest.mark.slow  # 15 training iterations: seconds, the longest in-process training of the suite
def test_dqn_beats_random_policy_on_small_flocking(tmp_path):
    cfg = compose_config(SMALL)
    trainer = Trainer(cfg, tmp_path)
    trainer.run()
    env = build_env(cfg.task, cfg.observation, num_envs=8, seed=777)
    learned = rollout(trainer.algorithm.policy_for(10), env, steps=30)["reward_mean"][1:].mean()
    env.set_seed(777)
    random = rollout(RandomPolicy(env), env, steps=30)["reward_mean"][1:].mean()
    print(f"learned {float(learned):.3f} vs random {float(random):.3f}")
    assert learned > random + 0.3, (float(learned), float(random))
