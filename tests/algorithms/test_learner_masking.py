"""Learners under an open population (issue 37): a dead agent's transitions change neither the DQN / VDN loss nor
the PPO advantages and loss of the alive agents; a death ends the agent's episode for the learner.

Reference: the same batch with every entry that starts dead overwritten by garbage (observation, action, reward, next
observation) gives the same numbers; a control overwrites one alive entry and must change them.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from _cli import tiny_config
from tensordict import TensorDictBase

from scarlib.algorithms.base import ALIVE, LEARN, OBS, mark_deaths
from scarlib.config.build import build_algorithm, build_env

CHURN = ("task.fail_at_step=3", "task.fail_fraction=0.4", "task.join_rate=0.2", "task.fail_rate=0.05")


def _built(*overrides: str):
    cfg = tiny_config(*CHURN, *overrides, record_eval=False)
    torch.manual_seed(0)
    env = build_env(cfg.task, cfg.observation, cfg.trainer.num_envs, seed=0)
    algo = build_algorithm(cfg, env)
    batch = env.rollout(10, algo.collection_policy, break_when_any_done=False)
    return env, algo, batch


def _spoil(batch: TensorDictBase, where: torch.Tensor) -> TensorDictBase:
    """``batch`` with the per-agent entries selected by ``where`` ``[B, T, N]`` overwritten by garbage."""
    out = batch.clone()
    w = where[..., None]
    for key in (OBS, ("next", *OBS)):
        out.set(key, torch.where(w, torch.full_like(out.get(key), 7.5), out.get(key)))
    reward = ("next", "agents", "reward")
    out.set(reward, torch.where(w, torch.full_like(out.get(reward), -99.0), out.get(reward)))
    action = ("agents", "action")
    out.set(action, torch.where(where, (out.get(action) + 3) % 8, out.get(action)))
    return out


def _dead_start(batch: TensorDictBase) -> torch.Tensor:
    return ~batch.get(ALIVE)[..., 0]


def _one_alive(batch: TensorDictBase) -> torch.Tensor:
    alive = batch.get(ALIVE)[..., 0] & batch.get(("next", *ALIVE))[..., 0]
    only = torch.zeros_like(alive)
    only.view(-1)[int(alive.view(-1).nonzero()[0])] = True
    return only


def test_the_batch_has_dead_starts_and_deaths():
    _, _, batch = _built()
    alive, after = batch.get(ALIVE)[..., 0], batch.get(("next", *ALIVE))[..., 0]
    assert bool((~alive).any()) and bool((alive & ~after).any())  # the tests below are not vacuous


@pytest.mark.parametrize("mode, n_steps", [("ctde", 1), ("dtde", 1), ("ctde", 3)])
def test_dead_transitions_do_not_change_the_dqn_loss(mode, n_steps):
    _, algo, batch = _built("algorithm=dqn", f"mode={mode}", f"algorithm.n_steps={n_steps}")
    frames = algo.transitions(batch).reshape(-1)
    assert torch.equal(frames.get(LEARN), batch.get(ALIVE).reshape(frames.get(LEARN).shape))

    def loss(b: TensorDictBase) -> torch.Tensor:
        return algo.loss(algo.transitions(b).reshape(-1))["loss"].detach()

    base = loss(batch)
    assert torch.equal(loss(_spoil(batch, _dead_start(batch))), base)
    assert not torch.equal(loss(_spoil(batch, _one_alive(batch))), base)  # the control: an alive entry counts


def test_a_death_terminates_the_agent_for_the_learner_only():
    _, algo, batch = _built("algorithm=dqn")
    died = batch.get(ALIVE) & ~batch.get(("next", *ALIVE))
    frames = algo.transitions(batch)
    assert torch.equal(frames.get(("next", "agents", "terminated")), died | batch.get(("next", "agents", "terminated")))
    assert not bool(batch.get(("next", "agents", "terminated")).any())  # the env's flags: no reset on a death


@pytest.mark.parametrize("mixer", ["team", "neighbourhood"])
def test_dead_agents_do_not_change_the_vdn_loss(mixer):
    _, algo, batch = _built("algorithm=vdn", f"algorithm.mixer={mixer}")

    def loss(b: TensorDictBase) -> torch.Tensor:
        algo.buffer.empty()
        algo.process(b)
        return algo.loss(algo.buffer[:])["loss"].detach()

    base = loss(batch)
    # both now and next dead: the agent is in no sum (a rejoin step's next value is the new life's, counted)
    gone = _dead_start(batch) & ~batch.get(("next", *ALIVE))[..., 0]
    assert bool(gone.any())
    spoiled = batch.clone()
    w = gone[..., None]
    for key in (OBS, ("next", *OBS)):
        spoiled.set(key, torch.where(w, torch.full_like(spoiled.get(key), 7.5), spoiled.get(key)))
    if mixer == "team":  # the neighbourhood mixer's mutual neighbours are read from the observations: keep them
        assert torch.allclose(loss(spoiled), base, rtol=0, atol=1e-6)
    assert not torch.equal(loss(_spoil(batch, _one_alive(batch))), base)


@pytest.mark.parametrize("critic", ["local", "centralized"])
def test_dead_transitions_change_neither_ppo_advantages_nor_its_loss(critic):
    _, algo, batch = _built("algorithm=ppo", f"algorithm.critic={critic}")

    def processed(b: TensorDictBase) -> TensorDictBase:
        algo.process(b)
        return algo.buffer[:].clone()

    base = processed(batch)
    where = _dead_start(batch)
    if critic == "local":
        spoiled = _spoil(batch, where)
    else:  # a centralized critic reads every agent's observation (a dead one's is zeros): spoil the rest
        spoiled = batch.clone()
        reward = ("next", "agents", "reward")
        spoiled.set(reward, torch.where(where[..., None], -99.0, spoiled.get(reward)))
    other = processed(spoiled)
    valid = base.get("shifted_valid")
    assert torch.equal(valid.reshape(-1), batch.get(ALIVE).reshape(-1))
    adv, adv2 = base.get(("agents", "advantage")), other.get(("agents", "advantage"))
    assert torch.equal(adv[valid], adv2[valid])
    l1 = {k: v.detach() for k, v in algo.loss(base).items() if k.startswith("loss")}
    l2 = {k: v.detach() for k, v in algo.loss(other).items() if k.startswith("loss")}
    assert all(torch.allclose(l1[k], l2[k], rtol=0, atol=1e-6) for k in l1)
    control = processed(_spoil(batch, _one_alive(batch)))
    assert not torch.equal(control.get(("agents", "advantage"))[valid], adv[valid])


def test_mark_deaths_terminates_exactly_the_dying_agents_on_a_copy():
    """What PPO's GAE stops at: ``terminated`` where alive -> dead (and nowhere else), the batch left as it was."""
    _, algo, batch = _built("algorithm=ppo")
    died = batch.get(ALIVE) & ~batch.get(("next", *ALIVE))
    b = batch.clone(recurse=False)
    mark_deaths(b)
    assert torch.equal(b.get(("next", "agents", "terminated")), died)
    assert not bool(batch.get(("next", "agents", "terminated")).any())  # the batch itself is left as it was


def test_n_step_windows_end_at_any_death_of_their_world_as_a_plain_loop_computes():
    _, algo, batch = _built("algorithm=dqn", "algorithm.n_steps=3", "algorithm.gamma=0.5")
    frames = algo.transitions(batch)
    reward = algo.learning_reward(batch)[..., 0].numpy()  # [B, T, N]
    alive, after = batch.get(ALIVE)[..., 0].numpy(), batch.get(("next", *ALIVE))[..., 0].numpy()
    died = alive & ~after
    env_done = batch.get(("next", "done"))[..., 0].numpy()
    term = batch.get(("next", "agents", "terminated"))[..., 0].numpy() | died
    nobs = batch.get(("next", *OBS)).numpy()
    b_, t_, n_ = reward.shape
    want_r, want_steps = np.zeros_like(reward), np.zeros(reward.shape, dtype=np.int64)
    want_term, want_obs = np.zeros_like(term), np.zeros_like(nobs)
    for b in range(b_):
        for t in range(t_):
            m = 0
            while m < 3 and t + m < t_:  # a window ends after the step of an episode's end or of any death
                m += 1
                if env_done[b, t + m - 1] or died[b, t + m - 1].any():
                    break
            last = t + m - 1
            want_r[b, t] = sum(0.5**k * reward[b, t + k] for k in range(m))
            want_steps[b, t], want_term[b, t], want_obs[b, t] = m, term[b, last], nobs[b, last]
    assert bool(died.any()) and bool((want_steps < 3).any()) and bool((want_steps == 3).any())  # not vacuous
    np.testing.assert_allclose(frames.get(("next", "agents", "reward"))[..., 0].numpy(), want_r, rtol=1e-6)
    np.testing.assert_array_equal(frames.get(("agents", "steps_to_next_obs"))[..., 0].numpy(), want_steps)
    np.testing.assert_array_equal(frames.get(("next", "agents", "terminated"))[..., 0].numpy(), want_term)
    np.testing.assert_array_equal(frames.get(("next", *OBS)).numpy(), want_obs)
    assert torch.equal(frames.get(LEARN), batch.get(ALIVE))  # a window that starts dead is not learnt
