"""model=comm (learned communication): the exchange against a dense adjacency-matrix GNN written here, masking and
permutation equivariance, the neighbour graph from the env to the learners' frames, training, and policy.pt2."""

from __future__ import annotations

import csv
import math

import pytest
import torch
from _cli import TINY_NO_RECORDING, run_cli, tiny_config
from torch.nn import functional as F  # noqa: N812
from torchrl.collectors import Collector
from torchrl.envs import ExplorationType, set_exploration_type
from torchrl.envs.utils import step_mdp

from scarlib.algorithms.base import message_budget
from scarlib.algorithms.comm import SOURCE_FAR, AgentLinear, CommNet, exchange
from scarlib.config.build import build_algorithm, build_env, validate_config
from scarlib.envs.swarm_env import MEMORY, MEMORY_UPDATE, NEIGHBOUR_VECTORS, NEIGHBOURS
from scarlib.runs.export import _reference_actions, export_policy, load_policy

AGGREGATES = ("mean", "max", "attention")


# -- a random swarm graph ---------------------------------------------------------------------------------------
def _graph(f: int, n: int, k: int, seed: int, dtype=torch.float64, empty: float = 0.25):
    """Positions, distinct neighbours per agent (never itself; −1 in some slots) and the vectors to them."""
    gen = torch.Generator().manual_seed(seed)
    pos = torch.randn(f, n, 2, generator=gen, dtype=dtype)
    idx = torch.empty(f, n, k, dtype=torch.long)
    for b in range(f):
        for i in range(n):
            others = torch.tensor([j for j in range(n) if j != i])
            idx[b, i] = others[torch.randperm(n - 1, generator=gen)[:k]]
    idx = torch.where(torch.rand(f, n, k, generator=gen) < empty, torch.full_like(idx, -1), idx)
    idx[0, 0] = -1  # one agent that hears nobody
    safe = idx.clamp(min=0)
    vec = torch.stack([pos[b][safe[b]] - pos[b][:, None, :] for b in range(f)])
    vec = torch.where((idx >= 0).unsqueeze(-1), vec, torch.zeros_like(vec))
    return pos, idx, vec


def _net(aggregate: str, relative: bool, n_agents: int | None = None, rounds: int = 2, act=torch.nn.Tanh):
    torch.manual_seed(0)
    net = CommNet(6, 4, [7, 5], 3, rounds, aggregate, relative, activation=act, n_agents=n_agents)
    return net.double()


# -- the dense reference: an adjacency-matrix GNN -----------------------------------------------------------------
def _linear(layer: AgentLinear, x: torch.Tensor) -> torch.Tensor:
    """``x [F, N, ..., in]`` through a shared layer, or agent by agent through per-agent layers."""
    w, b = layer.weight, layer.bias
    if w.dim() == 2:
        return x @ w.T + b
    return torch.stack([x[:, i] @ w[i].T + b[i] for i in range(w.shape[0])], dim=1)


def _dense(net: CommNet, obs: torch.Tensor, pos: torch.Tensor, idx: torch.Tensor, state: torch.Tensor | None = None):
    """The same network with messages by matrix products over A [F, N, N] (A[i, j] = 1: i hears j); with a carried
    ``state`` (model.memory) the gated update written out, returning the output and the new state."""
    f, n, _ = obs.shape
    adj = torch.zeros(f, n, n, dtype=obs.dtype)
    for b in range(f):
        for i in range(n):
            for j in idx[b, i].tolist():
                if j >= 0:
                    adj[b, i, j] = 1.0
    deg = adj.sum(-1, keepdim=True)
    vec = pos[:, None, :, :] - pos[:, :, None, :]  # V[i, j] = p_j - p_i
    act = net.act
    rep = None if state is None or not net.rep_size else state[..., : net.rep_size]
    h = obs if rep is None else torch.cat([obs, rep], dim=-1)
    for layer in net.encoder:
        h = act(_linear(layer, h))
    new_gradients = None
    if net.gradients:  # Bellman-Ford over the dense matrix, every pair's link cost written out
        d = 1 / state[..., net.rep_size :].clamp(1e-6, 1) - 1
        src = SOURCE_FAR * (1 - torch.sigmoid(_linear(net.source[0], obs)))
        pair = torch.cat([vec, vec.norm(dim=-1, keepdim=True)], dim=-1)
        cost = F.softplus(_linear(net.cost[0], pair))  # [F, N(receiver), N(sender), G]
        tau, count = net.temperature, 1 + adj.sum(-1, keepdim=True)
        for _ in range(net.gradient_rounds):  # softmin over the own source and every sender i hears, as exp sums
            heard = torch.where(adj.unsqueeze(-1) > 0, d[:, None, :, :] + cost, math.inf)
            e_src, e_heard = torch.exp(-src / tau), torch.exp(-heard / tau)
            total = e_src + e_heard.sum(2)
            d = -tau * torch.log(total / count)
            w = e_heard / total.unsqueeze(2)  # [F, N, N, G]
        unit = vec / vec.norm(dim=-1, keepdim=True).clamp(min=1e-12)
        heading = torch.einsum("fijg,fijc->figc", w, unit)
        h = act(_linear(net.fuse[0], torch.cat([h, 1 / (1 + d), heading.flatten(-2)], dim=-1)))
        new_gradients = 1 / (1 + d)
    for r in range(net.rounds):
        m = _linear(net.message[r], h)  # [F, N, M], sender j's message
        if net.relative:  # every pair's edge value, [F, N(receiver), N(sender), M]
            pairs = torch.cat([m[:, None, :, :].expand(f, n, n, -1), vec], dim=-1)
            e = act(_linear(net.edge[r], pairs))
        else:
            e = m[:, None, :, :].expand(f, n, n, -1)
        if net.how == "mean":
            agg = (adj.unsqueeze(-1) * e).sum(2) / deg.clamp(min=1) if net.relative else (adj @ m) / deg.clamp(min=1)
        elif net.how == "max":
            top = torch.where(adj.unsqueeze(-1) > 0, e, torch.tensor(-math.inf, dtype=obs.dtype)).amax(2)
            agg = torch.where(deg > 0, top, torch.zeros_like(top))
        else:
            q = _linear(net.query[r], h)  # [F, N, M]
            s = torch.einsum("fim,fijm->fij", q, e) / math.sqrt(net.message_dim)
            s = s.masked_fill(adj == 0, -math.inf)
            w = torch.where(deg > 0, torch.softmax(s, dim=-1), torch.zeros_like(s)).nan_to_num(0.0)
            agg = torch.einsum("fij,fijm->fim", w, e)
        h = act(_linear(net.update[r], torch.cat([h, agg], dim=-1)))
    if state is None:
        return _linear(net.head, h)
    parts = []
    if rep is not None:
        z = torch.sigmoid(_linear(net.gate[0], torch.cat([h, rep], dim=-1)))
        rep = (1 - z) * rep + z * torch.tanh(_linear(net.remember[0], h))
        parts.append(rep)
        h = torch.cat([h, rep], dim=-1)
    if new_gradients is not None:
        parts.append(new_gradients)
    return _linear(net.head, h), torch.cat(parts, dim=-1)


@pytest.mark.parametrize("aggregate", AGGREGATES)
@pytest.mark.parametrize("relative", [True, False])
@pytest.mark.parametrize("n_agents", [None, 6])
def test_the_exchange_matches_a_dense_adjacency_gnn_in_outputs_and_gradients(aggregate, relative, n_agents):
    pos, idx, vec = _graph(3, 6, 3, seed=1)
    obs = torch.randn(3, 6, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(2), requires_grad=True)
    posr = pos.clone().requires_grad_(True)
    net = _net(aggregate, relative, n_agents, act=torch.nn.ReLU)
    vec = torch.stack([posr[b][idx[b].clamp(min=0)] - posr[b][:, None, :] for b in range(3)])
    vec = torch.where((idx >= 0).unsqueeze(-1), vec, torch.zeros_like(vec))
    got = net(obs, idx, vec)
    want = _dense(net, obs, posr, idx)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
    weights = torch.randn(got.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    params = [obs, posr, *net.parameters()]
    g_got = torch.autograd.grad((got * weights).sum(), params, allow_unused=True)
    g_want = torch.autograd.grad((want * weights).sum(), params, allow_unused=True)
    for a, b in zip(g_got, g_want, strict=True):
        if b is None:
            assert a is None or bool((a == 0).all())
        else:
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)
    assert (g_got[1] is not None and bool(g_got[1].abs().sum() > 0)) == relative  # the vectors matter when used
    message = g_got[2 + [name for name, _ in net.named_parameters()].index("message.0.weight")]
    assert bool(message.abs().sum() > 0)  # the outputs depend on what the neighbours sent


@pytest.mark.parametrize("aggregate", AGGREGATES)
def test_autograd_gradcheck_of_the_exchange(aggregate):
    _, idx, vec = _graph(2, 5, 3, seed=4)
    net = _net(aggregate, relative=True)
    obs = torch.randn(2, 5, 6, dtype=torch.float64, generator=torch.Generator().manual_seed(5), requires_grad=True)
    vec = vec.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda o, v: net(o, idx, v), (obs, vec))
    values = torch.randn(2, 5, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: exchange(x, idx).values, (values,))


def test_exchange_gathers_within_each_frame_only():
    values = torch.arange(2 * 3, dtype=torch.float64).view(2, 3, 1)  # frame 1 holds 3, 4, 5
    idx = torch.tensor([[[1, -1], [2, 0], [-1, -1]], [[1, -1], [2, 0], [-1, -1]]])
    got = exchange(values, idx)
    assert got.values[..., 0].tolist() == [[[1, 0], [2, 0], [0, 0]], [[4, 0], [5, 3], [0, 0]]]
    assert got.mask.tolist() == (idx >= 0).tolist()


# -- masking and symmetry ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("aggregate", AGGREGATES)
def test_an_empty_slot_changes_nothing(aggregate):
    _, idx, vec = _graph(2, 6, 3, seed=6)
    net = _net(aggregate, relative=True)
    obs = torch.randn(2, 6, 6, dtype=torch.float64)
    base = net(obs, idx, vec)
    # an extra −1 slot whose vector is garbage: the same outputs
    more = torch.cat([idx, torch.full((2, 6, 1), -1)], dim=-1)
    garbage = torch.cat([vec, 1e3 * torch.randn(2, 6, 1, 2, dtype=torch.float64)], dim=-2)
    assert torch.equal(net(obs, more, garbage), base)
    # an agent nobody hears (rounds = 2: nor its hearers) cannot change anyone else's output
    lonely = idx.clone()
    lonely[lonely == 5] = -1
    before = net(obs, lonely, vec)
    obs2 = obs.clone()
    obs2[:, 5] += 10.0
    after = net(obs2, lonely, vec)
    assert torch.equal(after[:, :5], before[:, :5]) and not torch.equal(after[:, 5], before[:, 5])


@pytest.mark.parametrize("aggregate", AGGREGATES)
def test_permuting_the_agents_and_the_index_map_permutes_the_outputs(aggregate):
    _, idx, vec = _graph(2, 7, 3, seed=7)
    net = _net(aggregate, relative=True)
    obs = torch.randn(2, 7, 6, dtype=torch.float64)
    perm = torch.randperm(7, generator=torch.Generator().manual_seed(8))  # new agent a is old agent perm[a]
    inverse = torch.empty_like(perm)
    inverse[perm] = torch.arange(7)
    new_idx = idx[:, perm]
    new_idx = torch.where(new_idx >= 0, inverse[new_idx.clamp(min=0)], new_idx)
    torch.testing.assert_close(net(obs[:, perm], new_idx, vec[:, perm]), net(obs, idx, vec)[:, perm])


def test_leading_dims_are_frames_and_per_agent_layers_are_each_agents_own():
    _, idx, vec = _graph(6, 5, 2, seed=9)
    net = _net("mean", relative=True, n_agents=5)
    obs = torch.randn(6, 5, 6, dtype=torch.float64)
    flat = net(obs, idx, vec)
    assert torch.equal(net(obs.view(2, 3, 5, 6), idx.view(2, 3, 5, 2), vec.view(2, 3, 5, 2, 2)), flat.view(2, 3, 5, 4))
    layer = AgentLinear(3, 2, n_agents=4)
    x = torch.randn(2, 4, 3)
    want = torch.stack([F.linear(x[:, i], layer.weight[i], layer.bias[i]) for i in range(4)], dim=1)
    torch.testing.assert_close(layer(x), want)


def test_message_budget_is_rounds_times_message_dim_times_four():
    net = CommNet(4, 2, [8], message_dim=5, rounds=3)
    assert net.message_bytes_per_agent_step == 60
    assert message_budget({"name": "comm", "rounds": 3, "message_dim": 5}) == {"message_bytes_per_agent_step": 60.0}
    assert message_budget({"hidden": [64], "activation": "relu"}) == {}


def test_comm_options_are_checked_at_load():
    with pytest.raises(ValueError, match="model.aggregate"):
        validate_config(tiny_config("model=comm", "model.aggregate=sum"))
    with pytest.raises(ValueError, match="model.rounds"):
        validate_config(tiny_config("model=comm", "model.rounds=0"))


# -- the env's graph reaches the learners ------------------------------------------------------------------------
def test_the_env_writes_each_agents_first_k_slots_among_agents_only():
    cfg = tiny_config("task=leader")  # the leader is a scripted device after the agents
    env = build_env(cfg.task, cfg.observation, 2, seed=0)
    td = env.reset()
    idx, vec = td.get(NEIGHBOURS), td.get(NEIGHBOUR_VECTORS)
    n, k = env.n_agents, env.task.k
    assert idx.shape == (2, n, k) and idx.dtype == torch.int64 and vec.shape == (2, n, k, 2)
    topo = env.topology
    want = torch.where(topo.mask[:, :n, :k] & (topo.idx[:, :n, :k] < n), topo.idx[:, :n, :k], -1)
    assert torch.equal(idx, want) and int(idx.max()) < n
    assert torch.equal(vec, torch.where((want >= 0).unsqueeze(-1), topo.vec[:, :n, :k], 0.0))
    step = env.rand_step(td)
    assert step.get(("next", *NEIGHBOURS)).shape == (2, n, k)


def _collected(*overrides: str):
    cfg = tiny_config("model=comm", *overrides, record_eval=False)
    env = build_env(cfg.task, cfg.observation, cfg.trainer.num_envs, seed=0)
    algo = build_algorithm(cfg, env)
    collector = Collector(
        env, algo.collection_policy, frames_per_batch=20, total_frames=-1, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    collector.shutdown()
    return algo, batch


@pytest.mark.parametrize("algorithm", ["dqn", "vdn"])
def test_replay_frames_keep_their_own_graph_and_the_loss_reads_it(algorithm):
    algo, batch = _collected(f"algorithm={algorithm}")
    algo.process(batch)
    stored = algo.buffer.storage[: len(algo.buffer)]
    for key in (NEIGHBOURS, ("next", *NEIGHBOURS), NEIGHBOUR_VECTORS, ("next", *NEIGHBOUR_VECTORS)):
        assert torch.equal(stored.get(key), batch.get(key).reshape(-1, *batch.get(key).shape[2:])), key
    sample = stored[:8]
    loss = algo.loss(sample.clone())["loss"]
    cut = sample.clone()
    cut.set(NEIGHBOURS, torch.full_like(cut.get(NEIGHBOURS), -1))
    assert not torch.equal(algo.loss(cut)["loss"], loss)  # the online network listens to the stored graph
    algo.loss.zero_grad()
    loss.backward()
    message = algo.value_net[0].module.message[0].weight
    assert message.grad is not None and bool(message.grad.abs().sum() > 0)  # the gradient crosses the exchange
    before = message.detach().clone()
    algo.update()
    assert not torch.equal(message, before)


def test_ppo_minibatches_keep_the_graph_and_an_update_trains_the_messages():
    algo, batch = _collected("algorithm=ppo")
    algo.process(batch)
    assert algo.buffer is not None
    sample = algo.buffer.sample()
    assert NEIGHBOURS in sample.keys(True) and NEIGHBOUR_VECTORS in sample.keys(True)
    actor, critic = algo.actor.module[0].module, algo.critic.module
    assert isinstance(actor, CommNet) and isinstance(critic, CommNet)  # critic=local: it communicates too
    before = actor.message[0].weight.detach().clone()
    losses = algo.update()
    assert all(math.isfinite(v) for v in losses.values())
    assert not torch.equal(actor.message[0].weight, before)


def test_a_centralized_critic_stays_an_mlp_and_federated_mode_gets_per_agent_parameters():
    algo, _ = _collected("algorithm=ppo", "algorithm.critic=centralized")
    assert not isinstance(algo.critic.module, CommNet)
    algo, _ = _collected("mode=federated")
    params = algo.agent_parameters()
    assert params and all(p.shape[0] == algo.env.n_agents for p in params)


def test_tiny_training_reports_the_message_budget_and_exports_the_swarm_step(tmp_path):
    from scarlib.train.trainer import Trainer

    cfg = tiny_config("model=comm", "model.rounds=2", "model.aggregate=attention", record_eval=False)
    trainer = Trainer(cfg, tmp_path)
    trainer.run()
    with open(tmp_path / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 and all(float(r["message_bytes_per_agent_step"]) == 2 * 16 * 4 for r in rows)
    policy = load_policy(tmp_path)
    assert policy.communicates and policy.meta["message_bytes_per_agent_step"] == 128
    env = build_env(cfg.task, cfg.observation, 3, seed=5, n_agents=12)  # another N: the shared policy runs at any N
    td = env.reset()
    obs, idx, vec = td.get(("agents", "observation")), td.get(NEIGHBOURS), td.get(NEIGHBOUR_VECTORS)
    algo = trainer.algorithm
    assert torch.equal(policy(obs, idx, vec), _reference_actions(algo, 12, obs, (idx, vec)))
    few = idx[..., :2], vec[..., :2, :]  # another K: the program's slots are dynamic too
    assert torch.equal(policy(obs, *few), _reference_actions(algo, 12, obs, few))
    with pytest.raises(ValueError, match="neighbours must hold agent indices"):
        policy(obs, idx + 20, vec)


def test_a_non_finite_input_reaches_its_hearers_as_no_action(tmp_path):
    algo, batch = _collected("model.rounds=1")
    export_policy(algo, algo.env.n_agents, tmp_path)
    program = load_policy(tmp_path)._module
    first = batch[:, 0]
    obs, idx, vec = first.get(("agents", "observation")).clone(), first.get(NEIGHBOURS), first.get(NEIGHBOUR_VECTORS)
    obs[0, 3, 0] = float("nan")
    actions = program(obs, idx, vec)
    hearers = (idx[0] == 3).any(-1)
    assert actions[0, 3] == -1 and bool((actions[0][hearers] == -1).all())
    others = ~hearers
    others[3] = False
    assert bool((actions[0][others] >= 0).all()) and bool((actions[1] >= 0).all())


@pytest.mark.slow
def test_scarlib_train_tiny_with_model_comm_finishes(tmp_path):
    out = run_cli("scarlib-train", *TINY_NO_RECORDING, "model=comm", f"hydra.run.dir={tmp_path}")
    assert out.returncode == 0, out.stderr[-2000:]
    assert (tmp_path / "policy.pt2").is_file()
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    assert "message_bytes_per_agent_step" in header


@pytest.mark.parametrize("algorithm", ["dqn", "ppo"])
def test_a_resumed_comm_run_matches_the_uninterrupted_one(tmp_path, algorithm):
    from scarlib.train.trainer import Trainer

    common = ["model=comm", f"algorithm={algorithm}", "trainer.eval_every=2", "trainer.checkpoint_every=2"]
    full = tiny_config(*common, "trainer.iterations=4", record_eval=False)
    Trainer(full, tmp_path / "full").run()
    Trainer(tiny_config(*common, "trainer.iterations=2", record_eval=False), tmp_path / "cut").run()
    Trainer(full, tmp_path / "cut").run(resume=str(tmp_path / "cut"))
    assert (tmp_path / "cut" / "metrics.csv").read_bytes() == (tmp_path / "full" / "metrics.csv").read_bytes()


# -- model.memory: a learned rep carried by the env ----------------------------------------------------------------
@pytest.mark.parametrize("n_agents", [None, 6])
def test_the_memory_update_matches_the_dense_reference_in_outputs_and_gradients(n_agents):
    pos, idx, vec = _graph(3, 6, 3, seed=7)
    gen = torch.Generator().manual_seed(8)
    obs = torch.randn(3, 6, 6, dtype=torch.float64, generator=gen, requires_grad=True)
    state = (torch.rand(3, 6, 4, dtype=torch.float64, generator=gen) * 2 - 1).requires_grad_(True)
    torch.manual_seed(0)
    net = CommNet(6, 4, [7, 5], 3, 2, "attention", True, n_agents=n_agents, memory=4).double()
    out, new = net(obs, idx, vec, state)
    want_out, want_new = _dense(net, obs, pos, idx, state)
    torch.testing.assert_close(out, want_out, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(new, want_new, rtol=1e-10, atol=1e-12)
    assert net.in_keys[-1] == ("agents", "memory") and net.out_keys == [("agents", "memory_update")]
    head_only = torch.autograd.grad(out.sum(), [net.remember[0].weight, net.gate[0].weight, state], retain_graph=True)
    assert all(bool(g.abs().sum() > 0) for g in head_only)  # this step's output trains the update and reads the state
    params = [obs, state, *net.parameters()]
    total = lambda o, s: (o * 1.3).sum() + (s * 0.7).sum()  # noqa: E731
    g_got = torch.autograd.grad(total(out, new), params)
    g_want = torch.autograd.grad(total(want_out, want_new), params)
    for a, b in zip(g_got, g_want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)


def _memory_env(*overrides: str, n: int = 10):
    cfg = tiny_config("model=comm", "model.memory=3", f"task.n_agents={n}", *overrides, record_eval=False)
    return build_env(cfg.task, cfg.observation, 4, seed=3, memory=3)


def test_the_env_hands_back_the_update_zeros_for_the_dead_and_the_joined_and_keeps_a_non_deciders_state():
    env = _memory_env("task.fail_rate=0.2", "task.join_rate=0.3", "observation.clock_period=2")
    td = env.reset()
    assert torch.equal(td.get(MEMORY), torch.zeros(4, 10, 3))
    gen = torch.Generator().manual_seed(1)
    churned = torch.tensor(False)
    for _ in range(12):
        alive_before = env.state.alive.clone()
        decides = td.get(("agents", "decides"))[..., 0]
        old = td.get(MEMORY)
        td.set(("agents", "action"), torch.randint(0, env.task.n_actions, (4, 10), generator=gen))
        update = torch.rand(4, 10, 3, generator=gen) + 1.0  # never zero
        td.set(MEMORY_UPDATE, update)
        td = env.step(td)
        nxt, alive = td.get(("next", *MEMORY)), env.state.alive
        joined = alive & ~alive_before
        want = torch.where(decides[..., None], update, old)  # off its tick an agent keeps its state
        want = torch.where((alive & ~joined)[..., None], want, 0.0)
        assert torch.equal(nxt, want)
        churned = churned | joined.any() | (~alive).any()
        td = step_mdp(td)
    assert bool(churned)  # the case the zeros are for did occur
    scripted = env.step(env.rand_action(env.reset()))  # a policy that writes no update: zeros
    assert torch.equal(scripted.get(("next", *MEMORY)), torch.zeros(4, 10, 3))


def test_a_partial_reset_zeros_only_the_worlds_it_resets():
    env = _memory_env()
    td = env.reset()
    td.set(MEMORY, torch.ones(4, 10, 3))
    td.set("_reset", torch.tensor([True, False, True, False]).unsqueeze(-1))
    out = env.reset(td)
    assert torch.equal(out.get(MEMORY)[[0, 2]], torch.zeros(2, 10, 3))
    assert torch.equal(out.get(MEMORY)[[1, 3]], torch.ones(2, 10, 3))


@pytest.mark.parametrize("algorithm", ["dqn", "vdn", "ppo"])
def test_learners_store_the_carried_state_and_train_on_it(algorithm):
    cfg = tiny_config("model=comm", "model.memory=4", f"algorithm={algorithm}", record_eval=False)
    env = build_env(cfg.task, cfg.observation, cfg.trainer.num_envs, seed=0, memory=4)
    algo = build_algorithm(cfg, env)
    collector = Collector(
        env, algo.collection_policy, frames_per_batch=20, total_frames=-1, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    collector.shutdown()
    mem, nxt, update = batch.get(MEMORY), batch.get(("next", *MEMORY)), batch.get(MEMORY_UPDATE)
    assert torch.equal(nxt, update) and torch.equal(mem[:, 1:], nxt[:, :-1])  # the policy's own state, handed on
    assert bool(mem[:, 1:].abs().sum() > 0)
    algo.process(batch)
    if algorithm == "ppo":
        assert algo.buffer is not None
        sample = algo.buffer.sample()
        assert MEMORY in sample.keys(True)
        net = algo.actor.module[0].module
        before = net.remember[0].weight.detach().clone()
        algo.update()
        assert not torch.equal(net.remember[0].weight, before)
        return
    stored = algo.buffer.storage[: len(algo.buffer)]
    for key in (MEMORY, ("next", *MEMORY)):
        assert torch.equal(stored.get(key), batch.get(key).reshape(-1, *batch.get(key).shape[2:])), key
    sample = stored[:8]
    loss = algo.loss(sample.clone())["loss"]
    forgot = sample.clone()
    forgot.set(MEMORY, torch.zeros_like(forgot.get(MEMORY)))
    assert not torch.equal(algo.loss(forgot)["loss"], loss)  # the online network reads the stored state
    algo.loss.zero_grad()
    loss.backward()
    (net,) = [m for m in algo.value_net.modules() if isinstance(m, CommNet)]
    remember = net.remember[0].weight
    assert remember.grad is not None and bool(remember.grad.abs().sum() > 0)


def _step_alongside(policy, reference, env, td, state, steps: int = 4):
    """Step the exported program and the training policy side by side: the same actions and carried state, step
    after step, and the env hands the state back. Returns the last state and the last inputs."""
    for _ in range(steps):
        obs, idx, vec = td.get(("agents", "observation")), td.get(NEIGHBOURS), td.get(NEIGHBOUR_VECTORS)
        actions, state = policy(obs, idx, vec, state)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            td = reference(td)
        assert torch.equal(actions, td.get(("agents", "action")))
        assert torch.equal(state, td.get(MEMORY_UPDATE))
        td = step_mdp(env.step(td))
        assert torch.equal(td.get(MEMORY), state)
    return state, (obs, idx, vec)


def test_an_exported_memory_policy_steps_the_swarm_with_its_state(tmp_path):
    from scarlib.train.trainer import Trainer

    cfg = tiny_config("model=comm", "model.memory=5", "task=leader", record_eval=False)
    trainer = Trainer(cfg, tmp_path)
    trainer.run()
    policy = load_policy(tmp_path)
    assert policy.meta["memory"] == 5 and policy.meta["inputs"][-1] == "memory"
    env = build_env(cfg.task, cfg.observation, 3, seed=5, n_agents=12, memory=5)
    td = env.reset()
    reference = trainer.algorithm.policy_for(12)
    state = torch.zeros(3, 12, 5)
    state, (obs, idx, vec) = _step_alongside(policy, reference, env, td, state)
    with pytest.raises(ValueError, match=r"memory must be \[3, 12, 5\] float32"):
        policy(obs, idx, vec)


def test_a_resumed_memory_run_matches_the_uninterrupted_one(tmp_path):
    from scarlib.train.trainer import Trainer

    common = ["model=comm", "model.memory=3", "trainer.eval_every=2", "trainer.checkpoint_every=2"]
    full = tiny_config(*common, "trainer.iterations=4", record_eval=False)
    Trainer(full, tmp_path / "full").run()
    Trainer(tiny_config(*common, "trainer.iterations=2", record_eval=False), tmp_path / "cut").run()
    Trainer(full, tmp_path / "cut").run(resume=str(tmp_path / "cut"))
    assert (tmp_path / "cut" / "metrics.csv").read_bytes() == (tmp_path / "full" / "metrics.csv").read_bytes()


# -- learned gradients (model.gradients) --------------------------------------------------------------------------
def _dijkstra(n: int, edges: dict[int, list[tuple[int, float]]], sources: list[int]) -> list[float]:
    """Shortest distances from the nearest source, by Dijkstra over the reversed links (i hears j: j -> i)."""
    import heapq

    dist = [math.inf] * n
    heap = [(0.0, s) for s in sources]
    for s in sources:
        dist[s] = 0.0
    while heap:
        d, j = heapq.heappop(heap)
        if d > dist[j]:
            continue
        for i, w in edges.get(j, []):
            if d + w < dist[i]:
                dist[i] = d + w
                heapq.heappush(heap, (d + w, i))
    return dist


def test_relax_with_link_lengths_and_zero_sources_is_dijkstra():
    from scarlib.algorithms.comm import relax

    f, n, k = 2, 30, 4
    pos, idx, vec = _graph(f, n, k, seed=11)
    length = vec.norm(dim=-1, keepdim=True)  # [F, N, K, 1]
    sources = [[3, 17], [0]]
    src = torch.full((f, n, 1), 1e9, dtype=torch.float64)
    for b, ss in enumerate(sources):
        src[b, ss] = 0.0
    d, share = relax(torch.full_like(src, 1e9), src, length, idx, rounds=n)
    for b in range(f):
        edges: dict[int, list[tuple[int, float]]] = {}
        for i in range(n):
            for s, j in enumerate(idx[b, i].tolist()):
                if j >= 0:
                    edges.setdefault(j, []).append((i, float(length[b, i, s, 0])))
        want = _dijkstra(n, edges, sources[b])
        got = [math.inf if v >= 1e9 else v for v in d[b, :, 0].tolist()]
        assert got == pytest.approx(want, rel=1e-12)
        for i in range(n):  # all of a device's share on one neighbour of a shortest route (none at a source)
            won = share[b, i, :, 0]
            if i in sources[b] or math.isinf(want[i]):
                assert bool((won == 0).all())
            else:
                assert sorted(won.tolist()) == [0.0] * (k - 1) + [1.0]
                s = int(won.argmax())
                j = int(idx[b, i, s])
                assert want[j] + float(length[b, i, s, 0]) == pytest.approx(want[i], rel=1e-12)


def test_the_soft_relaxation_tends_to_the_exact_one_and_never_goes_below_it():
    from scarlib.algorithms.comm import relax

    _, idx, vec = _graph(2, 20, 4, seed=14)
    length = vec.norm(dim=-1, keepdim=True) + 0.5
    src = torch.full((2, 20, 1), 1e3, dtype=torch.float64)
    src[:, 0] = 0.0
    start = torch.full_like(src, 1e3)
    exact, _ = relax(start, src, length, idx, rounds=20)
    for tau in (1.0, 0.1, 1e-3):
        soft, share = relax(start, src, length, idx, rounds=20, temperature=tau)
        assert bool((soft >= exact - 1e-9).all())  # a mean of exponentials: never below the minimum
        assert bool(((share >= 0) & (share <= 1)).all()) and bool((share.sum(2) <= 1 + 1e-12).all())
    assert float((soft - exact).abs().max()) < 20 * 1e-3 * math.log(5) + 1e-9  # at most τ·ln(1 + K) per round


@pytest.mark.parametrize("n_agents", [None, 6])
@pytest.mark.parametrize("memory", [0, 3])
def test_learned_gradients_match_the_dense_reference_in_outputs_and_gradients(n_agents, memory):
    pos, idx, vec = _graph(3, 6, 3, seed=12)
    gen = torch.Generator().manual_seed(13)
    obs = torch.randn(3, 6, 6, dtype=torch.float64, generator=gen, requires_grad=True)
    rep = torch.rand(3, 6, memory, dtype=torch.float64, generator=gen) * 2 - 1
    carried = torch.rand(3, 6, 2, dtype=torch.float64, generator=gen)
    carried[0, :2] = 0.0  # the env's reset value: no route known
    state = torch.cat([rep, carried], dim=-1).requires_grad_(True)
    torch.manual_seed(0)
    net = CommNet(
        6,
        4,
        [7, 5],
        3,
        2,
        "max",
        True,
        n_agents=n_agents,
        memory=memory,
        gradients=2,
        gradient_rounds=3,
        gradient_temperature=0.7,
    )
    net = net.double()
    with torch.no_grad():  # own values of a few links (not FAR), competing with the relayed ones: both get gradients
        net.source[0].bias += 10.0
    posr = pos.clone().requires_grad_(True)
    vecr = torch.stack([posr[b][idx[b].clamp(min=0)] - posr[b][:, None, :] for b in range(3)])
    vecr = torch.where((idx >= 0).unsqueeze(-1), vecr, torch.zeros_like(vecr))
    out, new = net(obs, idx, vecr, state)
    want_out, want_new = _dense(net, obs, posr, idx, state)
    torch.testing.assert_close(out, want_out, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(new, want_new, rtol=1e-10, atol=1e-12)
    assert new.shape == (3, 6, memory + 2) and net.memory_size == memory + 2
    params = [obs, state, posr, *net.parameters()]
    total = lambda o, s: (o * 1.3).sum() + (s * 0.7).sum()  # noqa: E731
    g_got = torch.autograd.grad(total(out, new), params, allow_unused=True)
    g_want = torch.autograd.grad(total(want_out, want_new), params, allow_unused=True)
    for a, b in zip(g_got, g_want, strict=True):
        if b is None:
            assert a is None or bool((a == 0).all())
        else:
            torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-11)
    names = [name for name, _ in net.named_parameters()]
    for used in ("source.0.weight", "cost.0.weight", "fuse.0.weight"):  # the route's source and links are trained
        assert bool(g_got[3 + names.index(used)].abs().sum() > 0), used


def _path(n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A path of n devices 0.1 apart on the x axis (i hears i - 1 and i + 1), device 0 flagged: obs, nbrs, vectors."""
    i = torch.arange(n)
    idx = torch.stack([i - 1, torch.where(i + 1 < n, i + 1, -1)], dim=-1).unsqueeze(0)  # [1, N, 2]; -1: none
    step = torch.tensor([[-0.1, 0.0], [0.1, 0.0]]).expand(1, n, 2, 2)
    vec = torch.where((idx >= 0).unsqueeze(-1), step, torch.zeros_like(step))
    return (i == 0).float().view(1, n, 1), idx, vec


def test_a_learned_gradient_has_no_range_a_swarm_could_exceed():
    n, per_step = 400, 8
    flag, idx, vec = _path(n)
    net = CommNet(1, 2, [4], 2, rounds=1, gradients=1, gradient_rounds=per_step, gradient_temperature=None)
    with torch.no_grad():  # learned: the flagged device a source (logit +30); links one unit (the initial metric)
        net.source[0].weight.fill_(34.0)
        net.cost[0].weight.zero_()  # softplus(ln(e - 1)) = 1
    state = torch.zeros(1, n, 1)  # the env's reset value
    for _ in range(math.ceil(n / per_step)):  # carried step to step, per_step hops each
        _, state = net(flag, idx, vec, state)
    hops = torch.arange(n, dtype=torch.float32)  # the BFS distance on a path: the index
    torch.testing.assert_close((1 / state[0, :, 0] - 1), hops, rtol=1e-4, atol=1e-4)  # 399 hops, far past 20
    d = 1 / state - 1
    assert float(d.max()) < SOURCE_FAR  # the reset's "no route" is gone everywhere


def test_the_prediction_reads_the_learned_gradients_fields_directly():
    flag, idx, vec = _path(6)
    net = CommNet(1, 2, [4], 2, rounds=1, gradients=1, gradient_rounds=3, predict=2)
    assert net.predictor[0].weight.shape == (2, 4 + 3)  # the head's input and (1 / (1 + d), heading)
    with torch.no_grad():  # the fields reach the hidden state no longer: the prediction's own path is left
        net.fuse[0].weight[:, 4:].zero_()
        net.source[0].weight.fill_(8.0)  # device 0's own value 1000 x sigmoid(-4) = 18 links: it competes
    net(flag, idx, vec, torch.rand(1, 6, 1) * 0.5)
    assert net.prediction is not None
    net.prediction.sum().backward()
    assert net.source[0].weight.grad is not None and bool(net.source[0].weight.grad.abs().sum() > 0)
    assert net.cost[0].weight.grad is not None and bool(net.cost[0].weight.grad.abs().sum() > 0)


def test_learned_gradients_set_the_carried_size_the_budget_and_are_checked_at_load():
    from scarlib.algorithms.base import memory_size

    model = {"name": "comm", "rounds": 4, "message_dim": 16, "memory": 16, "gradients": 4}
    assert memory_size(model) == 20
    assert message_budget(model) == {"message_bytes_per_agent_step": 4 * (16 + 4) * 4.0}
    assert CommNet(4, 2, [8], 16, 4, memory=16, gradients=4).message_bytes_per_agent_step == 320
    model["gradient_rounds"] = 16
    assert message_budget(model) == {"message_bytes_per_agent_step": (4 * 16 + 16 * 4) * 4.0}
    assert CommNet(4, 2, [8], 16, 4, memory=16, gradients=4, gradient_rounds=16).message_bytes_per_agent_step == 512
    with pytest.raises(ValueError, match="model.gradients"):
        validate_config(tiny_config("model=comm", "model.gradients=-1"))
    with pytest.raises(ValueError, match="model.gradient_rounds"):
        validate_config(tiny_config("model=comm", "model.gradients=2", "model.gradient_rounds=0"))
    with pytest.raises(ValueError, match="model.gradient_temperature"):
        validate_config(tiny_config("model=comm", "model.gradients=2", "model.gradient_temperature=0"))
    for bad in ({"gradient_rounds": 0}, {"gradient_temperature": 0.0}, {"gradients": -1}):  # the Python API too
        with pytest.raises(ValueError, match="model.gradient"):
            CommNet(4, 2, [8], 3, **{"gradients": 2, **bad})


def test_an_exported_gradient_policy_steps_the_swarm_with_its_state(tmp_path):
    from scarlib.train.trainer import Trainer

    cfg = tiny_config(
        "model=comm", "model.memory=2", "model.gradients=3", "model.gradient_rounds=5", "task=leader", record_eval=False
    )
    trainer = Trainer(cfg, tmp_path)
    trainer.run()
    policy = load_policy(tmp_path)
    assert (policy.meta["memory"], policy.meta["gradients"], policy.meta["gradient_rounds"]) == (5, 3, 5)
    env = build_env(cfg.task, cfg.observation, 2, seed=6, n_agents=12, memory=5)
    td = env.reset()
    reference = trainer.algorithm.policy_for(12)
    state = torch.zeros(2, 12, 5)
    state, _ = _step_alongside(policy, reference, env, td, state)
    assert bool((state[..., 2:] > 0).all() and (state[..., 2:] <= 1).all())  # carried as 1 / (1 + d)


@pytest.mark.parametrize("algorithm", ["dqn", "vdn", "ppo"])
def test_every_learner_trains_the_learned_gradients_source_and_links(algorithm):
    cfg = tiny_config("model=comm", "model.gradients=2", "task=leader", f"algorithm={algorithm}", record_eval=False)
    env = build_env(cfg.task, cfg.observation, cfg.trainer.num_envs, seed=0, memory=2)
    algo = build_algorithm(cfg, env)
    collector = Collector(
        env, algo.collection_policy, frames_per_batch=40, total_frames=-1, auto_register_policy_transforms=False
    )
    batches = iter(collector)
    batch = next(batches)
    carried = batch.get(MEMORY_UPDATE)
    assert bool(((carried > 0) & (carried <= 1)).all())  # 1 / (1 + d): every route has a finite length
    trained = algo.actor.module[0].module if algorithm == "ppo" else None
    if trained is None:
        (trained,) = [m for m in algo.value_net.modules() if isinstance(m, CommNet)]
    before = [p.detach().clone() for p in (trained.source[0].weight, trained.cost[0].weight)]
    for _ in range(3):
        algo.process(batch)
        algo.update()
        batch = next(batches)
    collector.shutdown()
    after = (trained.source[0].weight, trained.cost[0].weight)
    assert not torch.equal(before[0], after[0]), "the sources were not trained"
    assert not torch.equal(before[1], after[1]), "the link metric was not trained"


# -- predicting the task's privileged fields (model.predict) ------------------------------------------------------
PRIVILEGED = ("agents", "privileged", "leader_direction")


def test_the_leader_env_writes_each_followers_unit_vector_to_the_leader():
    env = build_env(tiny_config("task=leader").task, tiny_config("task=leader").observation, 3, seed=1)
    td = env.reset()
    for _ in range(3):
        assert env.state is not None
        pos = env.state.positions.double()  # [B, N + 1, 2]: the leader is device N
        way = pos[:, -1:] - pos[:, :-1]
        angle = torch.atan2(way[..., 1], way[..., 0])  # the unit vector from the angle: not the task's own division
        expected = torch.stack([torch.cos(angle), torch.sin(angle)], dim=-1).float()
        assert torch.allclose(td.get(PRIVILEGED), expected, atol=1e-5)
        td = step_mdp(env.step(env.rand_action(td)))
    flocking = tiny_config()
    assert "privileged" not in build_env(flocking.task, flocking.observation, 1, seed=0).reset()["agents"].keys()


def test_model_predict_is_checked_at_load_against_the_tasks_privileged_fields():
    with pytest.raises(ValueError, match=r"model.predict=\['leader_direction'\].*allowed values.*\[\]"):
        cfg = tiny_config("model=comm", "model.predict=[leader_direction]", record_eval=False)  # flocking: none
        build_algorithm(cfg, build_env(cfg.task, cfg.observation, 1, seed=0))
    cfg = tiny_config("model=comm", "task=leader", "model.predict=[heading]", record_eval=False)
    with pytest.raises(ValueError, match=r"allowed values.*\['leader_direction'\]"):
        build_algorithm(cfg, build_env(cfg.task, cfg.observation, 1, seed=0))
    with pytest.raises(ValueError, match="model.predict_weight"):
        validate_config(tiny_config("model=comm", "task=leader", "model.predict_weight=0"))


def test_the_prediction_loss_is_the_masked_mean_squared_error_and_leaves_the_actions():
    from tensordict import TensorDict

    from scarlib.algorithms.base import LEARN, prediction_loss

    torch.manual_seed(0)
    _, idx, vec = _graph(2, 5, 3, seed=2, dtype=torch.float32)
    obs = torch.randn(2, 5, 4)
    plain, net = (CommNet(4, 3, [8], 3, rounds=2, aggregate="max", predict=p) for p in (0, 2))
    net.load_state_dict({**plain.state_dict(), **{k: v for k, v in net.state_dict().items() if "predictor" in k}})
    assert torch.equal(net(obs, idx, vec), plain(obs, idx, vec))  # the prediction adds an output, changes none
    with torch.no_grad():
        net.predictor[0].weight.zero_()
        net.predictor[0].bias.copy_(torch.tensor([0.5, -1.0]))  # predicts (0.5, -1) everywhere
    target = torch.tensor([1.0, 0.0]).expand(2, 5, 2).clone()  # squared errors 0.25 and 1: mean 0.625 per agent
    learn = torch.ones(2, 5, 1, dtype=torch.bool)
    learn[0, :3] = False
    target[1, 4] = torch.tensor([0.5, -1.0])  # this agent's error is 0
    frames = TensorDict({PRIVILEGED: target, LEARN: learn}, [2])
    net(obs, idx, vec)
    loss = prediction_loss(net, frames, {"predict": ["leader_direction"], "predict_weight": 2.0})
    assert loss is not None and math.isclose(loss.item(), 2.0 * (0.625 * 6) / 7, rel_tol=1e-6)  # 7 agents learn
    assert net.prediction is None  # read once
    with torch.no_grad():
        net(obs, idx, vec)
    with pytest.raises(RuntimeError, match="expected one prediction"):  # a forward without gradients keeps none
        prediction_loss(net, frames, {"predict": ["leader_direction"], "predict_weight": 2.0})


@pytest.mark.parametrize("algorithm", ["dqn", "vdn", "ppo"])
def test_every_learner_trains_the_predictor_and_reports_its_loss(algorithm):
    mixer = ["algorithm.mixer=team"] if algorithm == "vdn" else []
    cfg = tiny_config(
        "model=comm", "model.memory=2", "task=leader", f"algorithm={algorithm}", *mixer,
        "model.predict=[leader_direction]", record_eval=False,
    )  # fmt: skip
    env = build_env(cfg.task, cfg.observation, cfg.trainer.num_envs, seed=0, memory=2)
    algo = build_algorithm(cfg, env)
    assert algo.loss_keys[-1] == "loss_prediction"
    collector = Collector(
        env, algo.collection_policy, frames_per_batch=40, total_frames=-1, auto_register_policy_transforms=False
    )
    batch = next(iter(collector))
    collector.shutdown()
    trained = algo.actor.module[0].module if algorithm == "ppo" else None
    if trained is None:
        (trained,) = [m for m in algo.value_net.modules() if isinstance(m, CommNet)]
    before = trained.predictor[0].weight.detach().clone()  # nothing but the prediction loss reaches it
    algo.process(batch)
    losses = algo.update()
    assert losses["loss_prediction"] > 0
    assert not torch.equal(before, trained.predictor[0].weight), "the predictor was not trained"


def test_an_exported_predicting_policy_steps_the_swarm_as_the_training_policy(tmp_path):
    from scarlib.train.trainer import Trainer

    predict = "model.predict=[leader_direction]"
    cfg = tiny_config("model=comm", "model.memory=3", "task=leader", predict, record_eval=False)
    trainer = Trainer(cfg, tmp_path)
    trainer.run()
    header = (tmp_path / "metrics.csv").read_text().splitlines()[0].split(",")
    assert "loss_prediction" in header
    policy = load_policy(tmp_path)
    env = build_env(cfg.task, cfg.observation, 2, seed=4, n_agents=11, memory=3)
    _step_alongside(policy, trainer.algorithm.policy_for(11), env, env.reset(), torch.zeros(2, 11, 3))
