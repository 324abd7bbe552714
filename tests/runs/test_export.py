"""Policy export: ``policy.pt2`` (a torch.export program) and ``policy_weights.pt`` + ``policy.json`` reproduce the
greedy actions of ``algorithm.policy_for(N)`` exactly, in a fresh interpreter that imports only torch."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _cli import tiny_config

from scarlib.config.build import build_algorithm, build_env, compose_config
from scarlib.config.schema import ACTIVATION_NAMES
from scarlib.runs.export import (
    ACTIVATION_FUNCTIONS,
    METADATA_FILE,
    POLICY_FILE,
    WEIGHTS_FILE,
    GreedyPolicy,
    _reference_actions,
    export_policy,
    load_policy,
)

DOCS = Path(__file__).resolve().parents[2] / "docs" / "python-api.md"


def _plain_rebuild_snippet() -> str:
    """The documented plain-torch rebuild (docs/python-api.md), so the page shows code that is tested."""
    text = DOCS.read_text()
    match = re.search(r"<!-- tested: plain-torch rebuild -->\s*```python\n(.*?)```", text, re.S)
    assert match, "docs/python-api.md lost its plain-torch rebuild example"
    return match.group(1)


def _observations(n_agents: int, obs_size: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(5, n_agents, obs_size, generator=gen) * 2.0


# -- fast: the module itself ----------------------------------------------------------------------------------
def test_activation_names_match_the_schema():
    assert set(ACTIVATION_FUNCTIONS) == set(ACTIVATION_NAMES)


def test_greedy_policy_checks_its_arguments():
    w, b = [torch.zeros(8, 10)], [torch.zeros(8)]
    with pytest.raises(ValueError, match="activation='swish' is not valid"):
        GreedyPolicy(w, b, activation="swish")
    with pytest.raises(ValueError, match="greedy='sample' is not valid"):
        GreedyPolicy(w, b, greedy="sample")
    assert GreedyPolicy(w, b).n_agents is None
    assert GreedyPolicy([torch.zeros(3, 8, 10)], [torch.zeros(3, 8)]).n_agents == 3


def test_the_categorical_head_is_torchs_mode_even_on_near_ties():
    """A one-layer program whose logits are its input: its greedy action is torch's Categorical(logits).mode, tie
    for tie, on logits of 1e-6 where rounding decides (an earlier log_softmax formula picked another action)."""
    policy = GreedyPolicy([torch.eye(8)], [torch.zeros(8)], greedy="categorical_mode")
    logits = 1e-6 * torch.randn(64, 50, 8, generator=torch.Generator().manual_seed(0)).round(decimals=1)
    assert torch.equal(policy(logits), torch.distributions.Categorical(logits=logits).mode)


@pytest.mark.parametrize(("algorithm", "mode"), [("ppo", "ctde"), ("dqn", "dtde"), ("dqn-dueling", "ctde")])
def test_export_reproduces_the_policy_in_process(tmp_path, algorithm, mode):
    algorithm, dueling = algorithm.removesuffix("-dueling"), algorithm.endswith("-dueling")
    extra = ["algorithm.dueling=true"] if dueling else []
    cfg = compose_config(["experiment=tiny", f"algorithm={algorithm}", f"mode={mode}", *extra])
    env = build_env(cfg.task, cfg.observation, 1, seed=0)
    algo = build_algorithm(cfg, env)
    path = export_policy(algo, env.n_agents, tmp_path)
    assert path == tmp_path / POLICY_FILE and {p.name for p in tmp_path.iterdir()} == {
        POLICY_FILE,
        WEIGHTS_FILE,
        METADATA_FILE,
    }
    meta = json.loads((tmp_path / METADATA_FILE).read_text())
    assert meta["mode"] == mode and meta["share_params"] == (mode == "ctde") and meta["hidden"] == [64, 64]
    assert meta["greedy"] == ("categorical_mode" if algorithm == "ppo" else "dueling_argmax" if dueling else "argmax")
    assert meta["n_actions"] == 8
    program = torch.export.load(path)
    obs = _observations(env.n_agents, meta["obs_size"], seed=1)
    assert torch.equal(program.module()(obs), _reference_actions(algo, env.n_agents, obs))
    (example,), _ = program.example_inputs
    assert example.shape == (2, env.n_agents, meta["obs_size"])
    assert torch.equal(program.module()(obs[:1]), _reference_actions(algo, env.n_agents, obs[:1]))  # B = 1


def test_a_dtde_program_refuses_another_n(tmp_path):
    cfg = compose_config(["experiment=tiny", "mode=dtde"])
    env = build_env(cfg.task, cfg.observation, 1, seed=0)
    path = export_policy(build_algorithm(cfg, env), env.n_agents, tmp_path / "p.pt2")
    assert path == tmp_path / "p.pt2" and (tmp_path / WEIGHTS_FILE).is_file()
    with pytest.raises(Exception, match="size"):
        torch.export.load(path).module()(torch.zeros(1, env.n_agents + 1, env.obs_size))


# -- bad input (issue 35): non-finite observations never become actions; a wrong shape names the contract ----
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A tiny CTDE and a tiny DTDE policy exported once: ``{mode: (algorithm, n_agents, obs_size, run dir)}``."""
    out = {}
    for mode in ("ctde", "dtde"):
        cfg = compose_config(["experiment=tiny", f"mode={mode}"])
        env = build_env(cfg.task, cfg.observation, 1, seed=0)
        algo = build_algorithm(cfg, env)
        run_dir = tmp_path_factory.mktemp(mode)
        export_policy(algo, env.n_agents, run_dir)
        out[mode] = (algo, env.n_agents, env.obs_size, run_dir)
    return out


BAD = {(0, 1): float("nan"), (1, 0): float("inf"), (2, 3): float("-inf")}  # (env, agent): value in one feature


def _with_bad_values(obs: torch.Tensor) -> torch.Tensor:
    bad = obs.clone()
    for (b, n), value in BAD.items():
        bad[b, n, n % obs.shape[-1]] = value
    return bad


@pytest.mark.parametrize("mode", ["ctde", "dtde"])
def test_the_program_gives_no_action_to_a_non_finite_observation(exported, mode):
    algo, n_agents, obs_size, run_dir = exported[mode]
    obs = _observations(n_agents, obs_size, seed=3)
    got = torch.export.load(run_dir / POLICY_FILE).module()(_with_bad_values(obs))
    expected = _reference_actions(algo, n_agents, obs)  # the algorithm's own actions where the input is finite
    for b, n in BAD:
        expected[b, n] = -1  # never a valid action index (today: 0, a made-up action)
    assert torch.equal(got, expected)


def test_load_policy_refuses_non_finite_input_in_one_clear_error(exported):
    algo, n_agents, obs_size, run_dir = exported["ctde"]
    policy = load_policy(run_dir)  # the directory or the file
    obs = _observations(n_agents, obs_size, seed=4)
    assert torch.equal(policy(obs), _reference_actions(algo, n_agents, obs))
    assert torch.equal(load_policy(run_dir / POLICY_FILE)(obs[:1]), _reference_actions(algo, n_agents, obs[:1]))
    with pytest.raises(
        ValueError, match=r"not finite: 3 NaN/inf value\(s\), at \(env, agent\) \[\(0, 1\), \(1, 0\), \(2, 3\)\]"
    ):
        policy(_with_bad_values(obs))


@pytest.mark.parametrize("mode", ["ctde", "dtde"])
def test_a_wrong_shape_names_the_expected_one(exported, mode):
    _, n_agents, obs_size, run_dir = exported[mode]
    policy = load_policy(run_dir)
    agents = "N" if mode == "ctde" else str(n_agents)
    contract = re.escape(f"[B, N, obs_size] = [B, {agents}, {obs_size}] float32")
    cases = {
        (n_agents, obs_size): "got shape",  # 2-D: today IndexError: tuple index out of range
        (1, 2, n_agents, obs_size): "got shape",
        (2, n_agents, obs_size + 1): "got shape",
    }
    for shape, what in cases.items():
        with pytest.raises(ValueError, match=f"{contract}.*{what} {re.escape(str(list(shape)))}"):
            policy(torch.zeros(shape))
    with pytest.raises(ValueError, match=f"{contract}, got dtype torch.float64"):
        policy(torch.zeros(2, n_agents, obs_size, dtype=torch.float64))
    if mode == "dtde":
        with pytest.raises(ValueError, match=f"{contract} \\(per-agent parameters\\), got shape"):
            policy(torch.zeros(2, n_agents + 1, obs_size))
    with pytest.raises(TypeError, match="must be a torch.Tensor"):
        policy([[0.0] * obs_size] * n_agents)


# -- slow: a trained run, checked in a fresh interpreter with torch only ---------------------------------------
CHECK = r"""
import json, sys
from pathlib import Path
import torch
import torch.nn.functional as F

torch.set_num_threads(1)
run_dir, cases = Path(sys.argv[1]), torch.load(sys.argv[2], weights_only=True)
program = torch.export.load(run_dir / "policy.pt2")
policy = program.module()
for n, (obs, expected) in cases.items():
    got = policy(obs)
    assert got.dtype == torch.int64 and got.shape == expected.shape, (got.dtype, got.shape)
    assert torch.equal(got, expected), f"policy.pt2 differs at N={n}"
meta = json.loads((run_dir / "policy.json").read_text())
REBUILD
for n, (obs, expected) in cases.items():
    assert torch.equal(greedy_actions(obs), expected), f"the plain-torch rebuild differs at N={n}"
loaded = [m for m in sys.modules if m.split(".")[0] in ("scarlib", "torchrl", "tensordict", "hydra")]
assert not loaded, loaded
print("ok", sorted(cases))
"""


@pytest.mark.slow
@pytest.mark.parametrize(
    ("algorithm", "mode"), [("dqn", "ctde"), ("dqn", "dtde"), ("ppo", "ctde"), ("dqn-dueling", "ctde")]
)
def test_trained_policy_reproduced_with_torch_only(tmp_path, algorithm, mode):
    from scarlib.train.trainer import Trainer

    run_dir = tmp_path / "run"
    algorithm, dueling = algorithm.removesuffix("-dueling"), algorithm.endswith("-dueling")
    cfg = tiny_config(f"algorithm={algorithm}", f"mode={mode}", *(["algorithm.dueling=true"] if dueling else []))
    trainer = Trainer(cfg, run_dir)
    summary = trainer.run()
    assert summary["status"] == "finished"
    export_policy(trainer.algorithm, trainer.n_agents, run_dir)  # (the trainer writes it too, once hooked in)

    own = trainer.n_agents
    sizes = [own, 13, 1] if mode == "ctde" else [own]  # a shared policy runs at any N
    cases = {}
    for seed, n in enumerate(sizes):
        obs = _observations(n, trainer.env.obs_size, seed)
        cases[n] = (obs, _reference_actions(trainer.algorithm, n, obs))
    assert len(torch.unique(cases[own][1])) > 1  # a policy that does not answer everything the same
    torch.save(cases, tmp_path / "cases.pt")

    script = CHECK.replace("REBUILD", _plain_rebuild_snippet())
    out = subprocess.run(
        [sys.executable, "-c", script, str(run_dir), str(tmp_path / "cases.pt")],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.strip() == f"ok {sorted(cases)}"
