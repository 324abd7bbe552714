"""DQN, VDN and PPO through the real trainer (experiment=tiny), and what makes each what it is."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
import torch
from _cli import tiny_config
from tensordict import TensorDict
from torch.nn import functional as F  # noqa: N812

from scarlib.algorithms.base import ACTION, AGENTS, OBS, EnvInfo
from scarlib.config.build import build_algorithm, build_env, validate_config
from scarlib.tasks.flocking import Flocking
from scarlib.train.trainer import Trainer

#: Fewer optimizer steps per iteration for the replay-based algorithms (the default 50 is for real runs).
FEW_UPDATES = {"dqn": ["algorithm.updates_per_iteration=10"], "vdn": ["algorithm.updates_per_iteration=10"]}

# Every valid {algorithm, mode, critic} combination; each runs on both tasks.
COMBOS = [
    ("dqn", "ctde", []),
    ("dqn", "dtde", []),
    ("vdn", "ctde", []),
    ("ppo", "ctde", []),
    ("ppo", "dtde", []),
    ("ppo", "ctde", ["algorithm.critic=centralized"]),
    ("ppo", "dtde", ["algorithm.critic=centralized"]),
]


def _cfg(*overrides: str):
    return tiny_config(*overrides, record_eval=False)


def _rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("task", ["flocking", "leader"])
@pytest.mark.parametrize(
    ("algorithm", "mode", "extra"),
    COMBOS,
    ids=["-".join([a, m, *e]).replace("algorithm.critic=", "") for a, m, e in COMBOS],
)
def test_trains_through_the_trainer(tmp_path, task, algorithm, mode, extra):
    cfg = _cfg(f"task={task}", f"algorithm={algorithm}", f"mode={mode}", *extra, *FEW_UPDATES.get(algorithm, []))
    trainer = Trainer(cfg, tmp_path)
    summary = trainer.run()
    rows = _rows(tmp_path)
    assert len(rows) == cfg.trainer.iterations
    assert [int(r["iteration"]) for r in rows] == list(range(1, cfg.trainer.iterations + 1))
    keys = [*trainer.algorithm.loss_keys, *trainer.algorithm.diagnostic_keys]
    assert keys and all(k in rows[0] for k in keys)
    for row in rows:
        for k in keys:
            assert math.isfinite(float(row[k])), (k, row[k])
    assert math.isfinite(float(rows[-1]["eval_nn_dist_mean"]))
    assert (tmp_path / "checkpoints" / "last.pt").exists()
    assert summary["frames"] == cfg.trainer.iterations * cfg.trainer.frames_per_batch


def test_vdn_refuses_dtde():
    cfg = _cfg("algorithm=vdn", "mode=dtde")
    with pytest.raises(ValueError, match=r"mode=dtde.*\['ctde'\]"):
        Trainer(cfg, Path("/nonexistent-never-written"))


def test_ppo_rejects_an_unknown_critic():
    cfg = _cfg("algorithm=ppo", "algorithm.critic=global")
    with pytest.raises(
        ValueError,
        match=r"algorithm.critic='global' is not valid; allowed values: "
        r"\['local', 'centralized'\]",
    ):
        Trainer(cfg, Path("/nonexistent-never-written"))


@pytest.mark.parametrize("algorithm", ["ppo", "vdn"])
def test_same_config_and_seed_give_identical_metrics(tmp_path, algorithm):
    cfg = _cfg(f"algorithm={algorithm}", "seed=3", *FEW_UPDATES.get(algorithm, []))
    Trainer(cfg, tmp_path / "a").run()
    Trainer(cfg, tmp_path / "b").run()
    a, b = ((tmp_path / d / "metrics.csv").read_bytes() for d in "ab")
    assert a == b


def _built(*overrides: str):
    cfg = _cfg(*overrides)
    torch.manual_seed(0)
    env = build_env(cfg.task, cfg.observation, cfg.trainer.num_envs, seed=0)
    return cfg, env, build_algorithm(cfg, env)


def test_vdn_loss_is_the_mixed_team_td_loss():
    cfg, env, algo = _built("algorithm=vdn", "algorithm.mixer=team")
    batch = env.rollout(10, algo.collection_policy, break_when_any_done=False)
    algo.process(batch)
    sample = algo.buffer.sample()
    n = env.n_agents
    assert sample.get(("next", "reward")).shape == (cfg.algorithm.minibatch_size, 1)

    # The mixer's output is the sum of the chosen per-agent Q values.
    td = algo.loss.global_value_network(sample.clone())
    chosen = td.get((AGENTS, "chosen_action_value"))
    assert chosen.shape == (cfg.algorithm.minibatch_size, n, 1)
    torch.testing.assert_close(td.get("chosen_action_value"), chosen.sum(-2))

    # The loss is smooth-L1 between Σ_i Q(o_i, a_i) and r_team + γ (1 - term) Σ_i max_a Q_target(o'_i, a).
    with torch.no_grad():
        q = algo.value_net(sample.clone()).get((AGENTS, "action_value"))
        pred = q.gather(-1, sample.get(ACTION).unsqueeze(-1)).sum(dim=(-2, -1))
        with algo.loss.target_local_value_network_params.to_module(algo.value_net):
            q_next = algo.value_net(sample.get("next").clone()).get((AGENTS, "action_value"))
        not_term = (~sample.get(("next", "terminated"))).float().squeeze(-1)
        bootstrap = q_next.max(-1).values.sum(-1)
        target = sample.get(("next", "reward")).squeeze(-1) + cfg.algorithm.gamma * not_term * bootstrap
        expected = F.smooth_l1_loss(pred, target)
        torch.testing.assert_close(algo.loss(sample.clone())["loss"], expected)
        # and it is not the independent (per-agent) DQN loss
        per_agent_reward = batch.get(("next", AGENTS, "reward")).reshape(-1, n)
        assert not torch.allclose(sample.get(("next", "reward")).squeeze(-1)[:1], per_agent_reward[:1, 0])


def _values(algo, obs: torch.Tensor) -> torch.Tensor:
    td = TensorDict({AGENTS: TensorDict({"observation": obs}, obs.shape[:2])}, obs.shape[:1])
    with torch.no_grad():
        return algo.critic(td).get((AGENTS, "state_value")).squeeze(-1)


@pytest.mark.parametrize("mode", ["ctde", "dtde"])
@pytest.mark.parametrize("critic", ["local", "centralized"])
def test_ppo_centralized_critic_sees_all_agents(mode, critic):
    _, env, algo = _built("algorithm=ppo", f"mode={mode}", f"algorithm.critic={critic}")
    obs = env.reset().get(OBS)  # [B, N, F]
    base = _values(algo, obs)
    changed = obs.clone()
    changed[:, 1] += 1.0  # move agent 1's observation only
    after = _values(algo, changed)
    others = [i for i in range(env.n_agents) if i != 1]
    assert not torch.allclose(after[:, 1], base[:, 1])
    if critic == "centralized":
        assert not torch.allclose(after[:, others], base[:, others])
    else:
        torch.testing.assert_close(after[:, others], base[:, others])


def test_ppo_policy_runs_at_other_n_and_is_greedy_under_deterministic():
    from torchrl.envs import ExplorationType, set_exploration_type

    _, env, algo = _built("algorithm=ppo")
    policy = algo.policy_for(2 * env.n_agents)
    obs = torch.randn(3, 2 * env.n_agents, env.obs_size)
    td = TensorDict({AGENTS: TensorDict({"observation": obs}, obs.shape[:2])}, [3])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = policy(td)
    assert out.get(ACTION).shape == (3, 2 * env.n_agents)
    torch.testing.assert_close(out.get(ACTION), out.get((AGENTS, "logits")).argmax(-1))


def test_ppo_entropy_diagnostic_is_the_behaviour_policys_entropy_on_the_batch():
    """-Σ p log p of the softmax of the actor's own logits on every observation, written out by hand."""
    _, env, algo = _built("algorithm=ppo")
    batch = env.rollout(6, algo.collection_policy, break_when_any_done=False)
    algo.process(batch)
    net = algo.actor.module[0].module  # the logits network, run again outside the policy
    with torch.no_grad():
        p = torch.softmax(net(batch.get(OBS)), dim=-1)
    expected = float(-(p * torch.log(p)).sum(-1).mean())
    assert algo.diagnostics()["entropy"] == pytest.approx(expected, rel=1e-5)


def test_ppo_minibatches_are_clamped_and_count_optimizer_steps(monkeypatch):
    _, env, algo = _built(
        "algorithm=ppo", "algorithm.epochs=3", "algorithm.minibatch_size=7", "algorithm.max_updates_per_iteration=null"
    )
    batch = env.rollout(10, algo.collection_policy, break_when_any_done=False)  # [B=2, T=10] = 20 frames
    algo.process(batch)
    steps = []
    monkeypatch.setattr(algo.optimizer, "step", lambda *a, **k: steps.append(1))
    losses = algo.update()
    assert len(steps) == 3 * (20 // 7)
    assert set(losses) == set(algo.loss_keys)
    algo.minibatch_size = 1000  # larger than the batch: one full-batch step per epoch
    algo.process(batch)
    steps.clear()
    algo.update()
    assert len(steps) == 3
    assert math.isfinite(algo.diagnostics()["entropy"])
    info = EnvInfo.from_env(env)
    assert info.n_actions == Flocking.n_actions == 8  # experiment=tiny is flocking: N, S, E, W and diagonals
    assert info.n_actions == env.full_action_spec[ACTION].space.n


@pytest.mark.parametrize(
    ("algorithm", "extra"), [("ppo", []), ("vdn", []), ("dqn", []), ("dqn", ["algorithm.n_steps=3"])]
)
def test_resume_from_a_checkpoint_matches_the_uninterrupted_run(tmp_path, algorithm, extra):
    common = [
        f"algorithm={algorithm}",
        *extra,  # n-step windows end with each collected batch: nothing of them is carried past a checkpoint
        *(["algorithm.average_from_iteration=2"] if algorithm != "ppo" else []),  # the average is checkpointed
        "algorithm.lr_anneal_iterations=3",  # the schedule's position is part of the checkpoint
        "algorithm.lr_end=1e-4",
        "trainer.eval_every=2",
        "trainer.checkpoint_every=2",
        *FEW_UPDATES.get(algorithm, []),
    ]
    full = _cfg(*common, "trainer.iterations=4")
    Trainer(full, tmp_path / "full").run()
    Trainer(_cfg(*common, "trainer.iterations=2"), tmp_path / "cut").run()
    Trainer(full, tmp_path / "cut").run(resume=str(tmp_path / "cut"))
    assert (tmp_path / "cut" / "metrics.csv").read_bytes() == (tmp_path / "full" / "metrics.csv").read_bytes()


def test_update_cap_limits_optimizer_steps(monkeypatch):
    for algorithm, expected in (("ppo", 4), ("dqn", 4)):
        _, env, algo = _built(f"algorithm={algorithm}", "algorithm.max_updates_per_iteration=4")
        algo.process(env.rollout(10, algo.collection_policy, break_when_any_done=False))
        steps: list[int] = []
        monkeypatch.setattr(algo.optimizer, "step", lambda *a, _s=steps, **k: _s.append(1))
        algo.update()
        assert len(steps) == expected, algorithm


@pytest.mark.parametrize("share_params", [True, False])
def test_mlp_gradients_match_a_plain_torch_mlp(share_params):
    """make_mlp's nets (ctde: one net; dtde: vmapped per-agent nets) against nn.Sequential references."""
    from torchrl.data import Categorical

    from scarlib.algorithms.base import make_mlp

    n_agents, obs = 3, 10
    info = EnvInfo(n_agents, obs, 8, Categorical(8, shape=(n_agents,)))
    torch.manual_seed(0)
    mlp = make_mlp(info, 8, {"hidden": [32, 32], "activation": "relu"}, share_params=share_params)
    x = torch.randn(6, n_agents, obs)
    (mlp(x) ** 2).sum().backward()
    flat = mlp.params.flatten_keys(".")  # ctde: one parameter set; dtde: stacked over agents
    for agent in range(1 if share_params else n_agents):

        def own(t: torch.Tensor, agent: int = agent) -> torch.Tensor:
            return t if share_params else t[agent]

        reference = torch.nn.Sequential(
            torch.nn.Linear(obs, 32), torch.nn.ReLU(), torch.nn.Linear(32, 32), torch.nn.ReLU(), torch.nn.Linear(32, 8)
        )
        reference.load_state_dict({k: own(v.detach()) for k, v in flat.items()})
        (reference(x if share_params else x[:, agent]) ** 2).sum().backward()
        for key, ref_param in reference.named_parameters():
            torch.testing.assert_close(own(flat[key].grad), ref_param.grad, msg=key)


@pytest.mark.parametrize(
    "clip_mode, max_value, expected",
    [
        ("value", 0.5, [-0.5, -0.5]),  # gradients (3, 4) clamped to 0.5 each
        ("norm", 1.0, [-0.6, -0.8]),  # gradients (3, 4) have norm 5: rescaled to norm 1
        ("norm", 0.0, [-3.0, -4.0]),  # clipping off
    ],
)
def test_gradient_step_clips_then_steps(clip_mode, max_value, expected):
    from scarlib.algorithms.base import GradientStep

    p = torch.nn.Parameter(torch.zeros(2))
    step = GradientStep([p], optimizer="sgd", lr=1.0, clip_mode=clip_mode, max_value=max_value)
    step((p * torch.tensor([3.0, 4.0])).sum())
    torch.testing.assert_close(p.detach(), torch.tensor(expected))


def test_every_optimizer_name_the_schema_allows_is_built():
    from scarlib.algorithms.base import OPTIMIZERS
    from scarlib.config.schema import OPTIMIZER_NAMES

    assert set(OPTIMIZERS) == set(OPTIMIZER_NAMES)


def test_adam_steps_follow_the_adam_update_and_resume_identically():
    """Adam against the update written out (Kingma & Ba: bias-corrected moments, eps
    outside the root), five steps on a quadratic; three steps, a state-dict round trip and two more give the
    uninterrupted run's bits."""
    from scarlib.algorithms.base import GradientStep

    target = torch.tensor([1.0, -2.0, 0.5, 3.0], dtype=torch.float64)
    lr, (b1, b2), eps = 0.1, (0.9, 0.999), 1e-8

    def loss(p):
        return ((p - target) ** 2 * torch.arange(1, 5)).sum()

    x, m, v = (
        torch.zeros(4, dtype=torch.float64),
        torch.zeros(4, dtype=torch.float64),
        torch.zeros(4, dtype=torch.float64),
    )
    for t in range(1, 6):
        g = 2 * (x - target) * torch.arange(1, 5)
        m, v = b1 * m + (1 - b1) * g, b2 * v + (1 - b2) * g * g
        x = x - lr * (m / (1 - b1**t)) / ((v / (1 - b2**t)).sqrt() + eps)

    def steps(p, step, n):
        for _ in range(n):
            step(loss(p))

    p = torch.nn.Parameter(torch.zeros(4, dtype=torch.float64))
    steps(p, GradientStep([p], optimizer="adam", lr=lr, clip_mode="norm", max_value=0.0), 5)
    torch.testing.assert_close(p.detach(), x, rtol=1e-12, atol=1e-12)
    q = torch.nn.Parameter(torch.zeros(4, dtype=torch.float64))
    first = GradientStep([q], optimizer="adam", lr=lr, clip_mode="norm", max_value=0.0)
    steps(q, first, 3)
    second = GradientStep([q], optimizer="adam", lr=lr, clip_mode="norm", max_value=0.0)
    second.load_state_dict(first.state_dict())
    steps(q, second, 2)
    assert torch.equal(q.detach(), p.detach())


def test_learning_rate_falls_linearly_over_the_anneal_iterations_then_stays():
    from scarlib.algorithms.base import GradientStep

    p = torch.nn.Parameter(torch.zeros(1))
    step = GradientStep(
        [p], optimizer="sgd", lr=1.0, clip_mode="value", max_value=0.0, lr_end=0.2, lr_anneal_iterations=4
    )
    seen = []
    for _ in range(6):
        seen.append(step.optimizer.param_groups[0]["lr"])
        step((p * 0).sum())
        step.end_iteration()
    assert seen == pytest.approx([1.0, 0.8, 0.6, 0.4, 0.2, 0.2])  # 1 - 0.8·k/4, then lr_end
    resumed = GradientStep(
        [p], optimizer="sgd", lr=1.0, clip_mode="value", max_value=0.0, lr_end=0.2, lr_anneal_iterations=4
    )
    resumed.load_state_dict(step.state_dict())
    assert resumed.optimizer.param_groups[0]["lr"] == pytest.approx(0.2)
    with pytest.raises(ValueError, match=r"algorithm\.lr_end must be in \[0, algorithm\.lr=1\.0\]"):
        GradientStep([p], optimizer="sgd", lr=1.0, clip_mode="value", max_value=0.0, lr_end=2.0, lr_anneal_iterations=4)


def test_greedy_policy_is_the_mean_of_the_online_weights_from_the_averaging_iteration():
    _, env, algo = _built("algorithm.updates_per_iteration=3", "algorithm.average_from_iteration=2")
    snapshots = []
    for _ in range(4):
        algo.process(env.rollout(10, algo.collection_policy, break_when_any_done=False))
        algo.update()
        algo.end_iteration()
        snapshots.append([w.detach().clone() for w in algo.value_net.parameters()])
    expected = [torch.stack(ws).mean(0) for ws in zip(*snapshots[1:], strict=True)]  # iterations 2, 3 and 4
    for got, want in zip(algo.average_net.parameters(), expected, strict=True):
        torch.testing.assert_close(got, want)
    assert not torch.equal(expected[0], snapshots[-1][0])  # the average is not the last online network
    obs = env.reset()
    greedy = algo.policy_for(env.n_agents)(obs.clone())[ACTION]
    online = algo.value_net(obs.clone())[ACTION]
    assert greedy.shape == online.shape
    with torch.no_grad():  # the greedy action is the argmax of the averaged network's Q-values
        q = algo.average_net(obs.clone())[(AGENTS, "action_value")]
    torch.testing.assert_close(greedy, q.argmax(-1))
    wider = algo.policy_for(env.n_agents + 4)  # a shared policy at another N carries the average too
    for got, want in zip(wider.parameters(), expected, strict=True):
        torch.testing.assert_close(got, want)


def test_dueling_q_values_are_value_plus_centred_advantages():
    from scarlib.algorithms.layers import DuelingHead

    out = torch.tensor([[1.0, 2.0, 6.0, 10.0]])  # advantages 1, 2, 6 (mean 3), value 10
    torch.testing.assert_close(DuelingHead()(out), torch.tensor([[8.0, 9.0, 13.0]]))
    _, env, algo = _built("algorithm.dueling=true")
    td = algo.value_net(env.reset())
    raw = algo.value_net[0].module[0](td[OBS])  # the MultiAgentMLP: n_actions + 1 outputs
    assert raw.shape[-1] == env.task.n_actions + 1
    a, v = raw[..., :-1], raw[..., -1:]
    torch.testing.assert_close(td[(AGENTS, "action_value")], v + a - a.mean(-1, keepdim=True))
    torch.testing.assert_close(td[ACTION], td[(AGENTS, "action_value")].argmax(-1))


def test_replay_buffer_state_holds_only_the_filled_frames_and_restores_sampling():
    from tensordict import TensorDict
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers import RandomSampler

    from scarlib.algorithms.base import load_replay_buffer_state, replay_buffer_state

    def buffer():
        return TensorDictReplayBuffer(storage=LazyTensorStorage(1000), sampler=RandomSampler(), batch_size=8)

    full = buffer()
    full.extend(TensorDict({"x": torch.arange(60.0).reshape(30, 2)}, [30]))
    state = replay_buffer_state(full)
    assert state["frames"].batch_size == torch.Size([30]), "30 of 1000 frames stored, 30 saved"
    restored = buffer()
    load_replay_buffer_state(restored, state)
    assert len(restored) == 30
    torch.manual_seed(5)
    expected = [full.sample()["x"] for _ in range(3)]
    torch.manual_seed(5)
    assert all(torch.equal(a, restored.sample()["x"]) for a in expected)
    batch = TensorDict({"x": torch.full((5, 2), -1.0)}, [5])
    full.extend(batch)
    restored.extend(batch)  # the writer's cursor continues where it was
    assert torch.equal(full.storage[:35]["x"], restored.storage[:35]["x"])


@pytest.mark.parametrize("algorithm", ["dqn", "ppo", "vdn"])
def test_shaped_reward_is_the_potential_difference_and_telescopes(algorithm):
    """learning_reward against the hand-written shaping, and the discounted-sum identity of potential-based
    shaping over each episode: Σ γ^t r'_t = Σ γ^t r_t − Φ(s_0) + γ^T Φ(s_T), with Φ = c / (1 − γ)."""
    gamma, key, length = 0.9, "distance_to_leader", 10
    cfg, env, algo = _built(
        "task=leader",
        f"algorithm={algorithm}",
        f"algorithm.gamma={gamma}",
        f"task.episode_length={length}",
        f"algorithm.shaped_components=[{key}]",
    )
    # the reset state's component is the task's value at that state (the potential of the first step)
    reset = env.reset()
    pos, n = env.state.positions, env.n_agents  # the leader is the device after the followers
    by_hand = -cfg.task.leader_distance_weight * (pos[:, :n] - pos[:, n : n + 1]).pow(2).sum(-1).sqrt()
    torch.testing.assert_close(reset[AGENTS, "info", key][..., 0], by_hand)
    torch.manual_seed(1)
    batch = env.rollout(
        2 * length, algo.collection_policy, break_when_any_done=False, auto_reset=False, tensordict=reset
    )
    reward = batch["next", AGENTS, "reward"]
    now, after = batch[AGENTS, "info", key], batch["next", AGENTS, "info", key]
    shaped = algo.learning_reward(batch)
    torch.testing.assert_close(shaped, reward - after + (after - now) / (1 - gamma))
    discount = gamma ** torch.arange(length, dtype=torch.float32).view(1, length, 1, 1)
    phi = lambda c: c / (1 - gamma)  # noqa: E731  the potential
    for episode in (slice(0, length), slice(length, 2 * length)):
        c_now, c_after = now[:, episode], after[:, episode]
        torch.testing.assert_close(c_after[:, :-1], c_now[:, 1:])  # c(s') of one step is c(s) of the next
        torch.testing.assert_close(
            (discount * shaped[:, episode]).sum(1),
            (discount * reward[:, episode]).sum(1) - phi(c_now[:, 0]) + gamma**length * phi(c_after[:, -1]),
            rtol=1e-4,
            atol=1e-3,
        )
    before = reward.clone()
    algo.process(batch)
    torch.testing.assert_close(batch["next", AGENTS, "reward"], before)  # the batch keeps the env's reward


def test_shaped_components_are_checked_against_the_task_before_any_work(tmp_path):
    cfg = _cfg("task=leader", "algorithm.shaped_components=[distance]")
    with pytest.raises(ValueError, match=r"allowed values: \['collision', 'distance_to_leader'\]"):
        Trainer(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()
    with pytest.raises(ValueError, match="gamma < 1"):
        Trainer(_cfg("task=leader", "algorithm.gamma=1.0", "algorithm.shaped_components=[collision]"), tmp_path / "b")


def test_replay_holds_the_shaped_reward():
    cfg, env, algo = _built("task=leader", "algorithm=dqn", "algorithm.shaped_components=[distance_to_leader]")
    torch.manual_seed(1)
    batch = env.rollout(5, break_when_any_done=False)
    algo.process(batch)
    stored = algo.buffer[:]["next", AGENTS, "reward"]
    torch.testing.assert_close(stored, algo.learning_reward(batch).reshape(stored.shape))


@pytest.mark.parametrize("mode", ["ctde", "dtde"])
def test_n_step_dqn_sums_rewards_to_the_episode_or_batch_end_and_bootstraps_with_gamma_to_the_steps(mode):
    from scarlib.algorithms.dqn import STEPS_TO_NEXT_OBS

    n = 3
    cfg, env, algo = _built(
        f"mode={mode}", f"algorithm.n_steps={n}", "task.episode_length=5", "algorithm.loss_function=l2"
    )
    gamma, steps = cfg.algorithm.gamma, 12  # episodes end at steps 5 and 10: windows stop there and at 12
    batch = env.rollout(steps, algo.collection_policy, break_when_any_done=False)
    frames = algo.transitions(batch)
    reward, done = batch.get(("next", AGENTS, "reward")), batch.get(("next", "done")).squeeze(-1)
    for b in range(batch.shape[0]):
        for t in range(steps):
            k, ret = 1, reward[b, t].clone()  # the reference: one env step at a time
            while k < n and t + k < steps and not done[b, t + k - 1]:
                ret += gamma**k * reward[b, t + k]
                k += 1
            last = t + k - 1
            torch.testing.assert_close(frames.get(("next", AGENTS, "reward"))[b, t], ret)
            torch.testing.assert_close(frames.get(("next", *OBS))[b, t], batch.get(("next", *OBS))[b, last])
            assert (frames.get(STEPS_TO_NEXT_OBS)[b, t] == k).all()
            for key in ("done", "terminated"):
                assert torch.equal(frames.get(("next", AGENTS, key))[b, t], batch.get(("next", AGENTS, key))[b, last])
    assert frames.get(STEPS_TO_NEXT_OBS).max() == n and frames.get(STEPS_TO_NEXT_OBS).min() == 1

    # The loss bootstraps each transition with gamma ** (its steps): mean of (Q(o, a) - target)^2 over agents.
    sample = frames.reshape(-1)
    with torch.no_grad():
        q = algo.value_net(sample.clone()).get((AGENTS, "action_value"))
        pred = q.gather(-1, sample.get(ACTION).unsqueeze(-1)).squeeze(-1)
        with algo.loss.target_value_network_params.to_module(algo.value_net):
            q_next = algo.value_net(sample.get("next").clone()).get((AGENTS, "action_value"))
        greedy_next = algo.value_net(sample.get("next").clone()).get((AGENTS, "action_value")).argmax(-1, True)
        bootstrap = q_next.gather(-1, greedy_next).squeeze(-1)  # double DQN: the online net picks the action
        not_term = (~sample.get(("next", AGENTS, "terminated"))).float().squeeze(-1)
        discount = gamma ** sample.get(STEPS_TO_NEXT_OBS).squeeze(-1).double()
        target = sample.get(("next", AGENTS, "reward")).squeeze(-1) + (discount * not_term * bootstrap).float()
        torch.testing.assert_close(algo.loss(sample.clone())["loss"], F.mse_loss(pred, target))


def test_n_step_dqn_refuses_a_non_positive_count_and_vdn():
    with pytest.raises(ValueError, match=r"algorithm.n_steps=0 is not valid; allowed range: \[1, inf\)"):
        validate_config(_cfg("algorithm.n_steps=0"))  # the schema's domain, checked at load
    with pytest.raises(ValueError, match=r"algorithm.n_steps=2 is not supported by vdn; set algorithm.n_steps=1"):
        _built("algorithm=vdn", "algorithm.n_steps=2")
