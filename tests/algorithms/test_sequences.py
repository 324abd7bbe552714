"""Replayed windows trained through time (``algorithm.sequence_length`` > 1 with ``model.memory``)."""

from __future__ import annotations

import pytest
import torch
from _cli import tiny_config
from tensordict import TensorDict
from torchrl.collectors import Collector

from algorithms.dqn import CARRIED, windows
from scarlib.algorithms.base import LEARN, OBS
from scarlib.config.build import build_algorithm, build_env, validate_config
from scarlib.envs.swarm_env import MEMORY

SEQUENCES = ["model=comm", "model.memory=3", "algorithm.sequence_length=4", "algorithm.minibatch_size=8"]


def _collected(*overrides: str, frames: int = 40):
    cfg = tiny_config(*SEQUENCES, *overrides, record_eval=False)
    env = build_env(cfg.task, cfg.observation, cfg.trainer.num_envs, seed=0, memory=3)
    algo = build_algorithm(cfg, env)
    collector = Collector(
        env, algo.collection_policy, frames_per_batch=frames, total_frames=-1, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    collector.shutdown()
    return algo, batch


def test_windows_hold_consecutive_steps_and_every_frame():
    frames = TensorDict({"t": torch.arange(10).expand(3, 10), "w": torch.arange(3)[:, None].expand(3, 10)}, [3, 10])
    w = windows(frames, 4)  # starts 0, 4 and 6 (the last ends at step 10)
    assert w.shape == (9, 4)
    assert torch.equal(w["t"][:3], torch.tensor([[0, 1, 2, 3], [4, 5, 6, 7], [6, 7, 8, 9]]))
    assert torch.equal(w["w"], torch.arange(3).repeat_interleave(3)[:, None].expand(9, 4))  # one world per window
    for world in range(3):
        assert set(w["t"][w["w"][:, 0] == world].flatten().tolist()) == set(range(10))
    with pytest.raises(ValueError, match=r"algorithm.sequence_length=11 is longer than the 10 steps"):
        windows(frames, 11)


def test_carried_marks_exactly_the_steps_whose_update_the_env_handed_on():
    # churn, clocks and a short episode: every way the env replaces a state occurs
    algo, batch = _collected(
        "task.fail_rate=0.2", "task.join_rate=0.3", "observation.clock_period=2", "task.episode_length=6"
    )
    algo.process(batch)
    stored = algo.buffer.storage[: len(algo.buffer)]
    alive, nxt_alive = batch.get(("agents", "alive")), batch.get(("next", "agents", "alive"))
    decides, done = batch.get(("agents", "decides")), batch.get(("next", "done")).unsqueeze(-2)
    want = alive & nxt_alive & decides & ~done  # the env's rule (docs/learned-fields.md), restated
    assert bool((~want).any()) and bool(want.any())
    got = windows(batch.select().set(CARRIED, want), 4).get(CARRIED)
    assert torch.equal(stored.get(CARRIED), got)


def test_the_unroll_recomputes_the_stored_state_with_unchanged_weights():
    algo, batch = _collected("task.episode_length=6")
    algo.process(batch)
    sample = algo.buffer.storage[: len(algo.buffer)]
    frames = algo.unroll(sample)
    assert torch.allclose(frames.get(MEMORY), sample.get(MEMORY).reshape(-1, *frames.get(MEMORY).shape[1:]), atol=1e-5)


@pytest.mark.parametrize("burn_in", [0, 2])
def test_the_last_steps_loss_reaches_the_first_steps_input_through_time_after_the_burn_in(burn_in):
    algo, batch = _collected(f"algorithm.burn_in={burn_in}")
    algo.process(batch)
    sample = algo.buffer.storage[:2].clone()
    obs = sample.get(OBS).clone().requires_grad_(True)
    sample.set(OBS, obs)
    last = torch.zeros(*sample.shape, *obs.shape[2:-1], 1, dtype=torch.bool)
    last[:, -1] = True
    sample.set(LEARN, last)  # only the window's last step is learnt
    algo.loss(algo.unroll(sample))["loss"].backward()
    reach = obs.grad.abs().sum(dim=(0, 2, 3))  # per window step
    assert bool(reach[-1] > 0)
    for t in range(3):  # step t's input reaches the last step only through the recomputed memory
        assert bool(reach[t] > 0) == (t >= burn_in), (t, reach)


def test_sequence_options_are_checked_before_any_work():
    with pytest.raises(ValueError, match=r"algorithm.sequence_length=4 trains a carried state through time"):
        _collected("model.memory=0")
    with pytest.raises(ValueError, match=r"algorithm.minibatch_size=6 must be a multiple of"):
        _collected("algorithm.minibatch_size=6")
    with pytest.raises(ValueError, match=r"algorithm.burn_in=4 is not valid; allowed range: \[0, "):
        _collected("algorithm.burn_in=4")
    cfg = tiny_config(*SEQUENCES, "trainer.frames_per_batch=6", "trainer.num_envs=2", record_eval=False)
    with pytest.raises(ValueError, match=r"algorithm.sequence_length=4 is longer than the 3 steps each world"):
        validate_config(cfg)


def test_vdn_stores_windows_too():
    algo, batch = _collected("algorithm=vdn")
    algo.process(batch)
    assert algo.buffer.storage[0].shape == (4,) and CARRIED in algo.buffer.storage[0].keys(True)
    assert bool(torch.isfinite(torch.tensor(algo.update()["loss_qvalue"])))


def test_a_resumed_sequence_run_matches_the_uninterrupted_one(tmp_path):
    from scarlib.train.trainer import Trainer

    common = [*SEQUENCES, "algorithm.burn_in=1", "trainer.eval_every=2", "trainer.checkpoint_every=2"]
    full = tiny_config(*common, "trainer.iterations=4", record_eval=False)
    Trainer(full, tmp_path / "full").run()
    Trainer(tiny_config(*common, "trainer.iterations=2", record_eval=False), tmp_path / "cut").run()
    Trainer(full, tmp_path / "cut").run(resume=str(tmp_path / "cut"))
    assert (tmp_path / "cut" / "metrics.csv").read_bytes() == (tmp_path / "full" / "metrics.csv").read_bytes()
