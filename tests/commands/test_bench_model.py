"""scarlib-bench with learned messages: the train row names the network it really built and times its greedy
evaluation; the model row's memory counts what autograd saves, grows linearly in N and with the rounds."""

from __future__ import annotations

import pytest
import torch

from scarlib.commands import bench

TRAIN_KEYS = {
    "model",
    "message_bytes_per_agent_step",
    "agent_steps_per_s",
    "collect_agent_steps_per_s",
    "eval_agent_steps_per_s",
    "eval_steps",
    "peak_rss_mb",
}
MODEL_KEYS = {
    "bench",
    "task",
    "mode",
    "model",
    "n_agents",
    "num_envs",
    "hidden",
    "rounds",
    "aggregate",
    "memory",
    "k",
    "message_bytes_per_agent_step",
    "parameters",
    "ms",
    "saved_mib",
    "saved_bytes_per_agent",
    "rss_growth_mb",
    "peak_rss_mb",
}
TINY_TRAIN = ["task.episode_length=10", "algorithm.max_updates_per_iteration=2"]


def test_saved_tensor_bytes_counts_each_saved_storage_once_and_leaves_parameters_out():
    x = torch.ones(1000, requires_grad=True)
    assert bench.saved_tensor_bytes(lambda: x.exp())[1] == 4000  # exp saves its result
    assert bench.saved_tensor_bytes(lambda: x * x)[1] == 4000  # x saved twice: one storage
    w = torch.nn.Parameter(torch.ones(500))
    y = torch.ones(500, dtype=torch.float64, requires_grad=True)
    _, with_w = bench.saved_tensor_bytes(lambda: y * w)  # mul saves both operands (both need a gradient)
    _, without_w = bench.saved_tensor_bytes(lambda: y * w, exclude=[w])
    assert (with_w, without_w) == (4000 + 2000, 4000)
    assert bench.saved_tensor_bytes(lambda: x.detach() + 1)[1] == 0  # no graph, nothing saved


@pytest.mark.parametrize(("extra", "model", "budget"), [([], "mlp", 0.0), (["model=comm"], "comm", 64.0)])
def test_train_row_names_the_network_it_built_and_times_the_greedy_evaluation(extra, model, budget):
    row = bench.bench_train(n_agents=8, num_envs=2, frames_per_batch=20, iterations=2, extra=[*TINY_TRAIN, *extra])
    assert TRAIN_KEYS <= set(row) and row["bench"] == "train"
    assert row["model"] == model and row["message_bytes_per_agent_step"] == budget  # 1 round x 16 floats x 4 B
    assert row["eval_steps"] == 10 and row["eval_agent_steps_per_s"] > 0 and row["agent_steps_per_s"] > 0


def test_model_row_is_the_comm_forward_backward_and_linear_in_n():
    small = bench.bench_model(n_agents=40, num_envs=2, passes=2)
    large = bench.bench_model(n_agents=160, num_envs=2, passes=2)
    assert set(small) == MODEL_KEYS and small["bench"] == "model"
    assert small["model"] == "comm" and small["k"] == 5 and small["message_bytes_per_agent_step"] == 64.0
    assert small["parameters"] == large["parameters"]  # one shared network at any N
    assert small["saved_mib"] > 0 and large["saved_bytes_per_agent"] == pytest.approx(
        small["saved_bytes_per_agent"], rel=0.02
    )  # O(N·K): the same bytes per agent at 4x the agents
    assert large["saved_mib"] == pytest.approx(4 * small["saved_mib"], rel=0.02)


def test_model_row_grows_with_rounds_and_without_the_exchange_is_smaller():
    one = bench.bench_model(n_agents=40, passes=2)
    two = bench.bench_model(n_agents=40, passes=2, extra=["model.rounds=2", "model.aggregate=attention"])
    mlp = bench.bench_model(n_agents=40, passes=2, extra=["model=mlp"])
    assert (two["rounds"], two["aggregate"], two["message_bytes_per_agent_step"]) == (2, "attention", 128.0)
    assert two["saved_mib"] > one["saved_mib"] > mlp["saved_mib"] > 0
    assert mlp["model"] == "mlp" and mlp["message_bytes_per_agent_step"] == 0.0 and mlp["k"] is None
    kept = bench.bench_model(n_agents=40, passes=2, extra=["model.memory=8"])
    assert (kept["memory"], one["memory"]) == (8, 0) and kept["saved_mib"] > one["saved_mib"]  # the rep's gates
    assert kept["message_bytes_per_agent_step"] == one["message_bytes_per_agent_step"]  # the state is not sent
