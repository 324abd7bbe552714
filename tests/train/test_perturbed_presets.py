"""The issue-37 presets compose to their base preset plus the perturbation only, and pass the trainer's checks."""

from __future__ import annotations

from omegaconf import OmegaConf

from scarlib.config.build import build_env, compose_config, validate_config


def _diff(a, b) -> dict:
    fa, fb = (OmegaConf.to_container(c, resolve=True) for c in (a, b))

    def flat(d, p=""):
        return {
            k2: v2
            for k, v in d.items()
            for k2, v2 in (flat(v, f"{p}{k}.").items() if isinstance(v, dict) else {f"{p}{k}": v}.items())
        }

    xa, xb = flat(fa), flat(fb)
    return {k: (xa.get(k), xb.get(k)) for k in set(xa) | set(xb) if xa.get(k) != xb.get(k)}


def test_flocking_churn_dqn_is_flocking_ctde_dqn_with_churn():
    cfg, base = compose_config(["experiment=flocking_churn_dqn"]), compose_config(["experiment=flocking_ctde_dqn"])
    assert _diff(base, cfg) == {
        "task.fail_at_step": (None, 50),
        "task.fail_fraction": (0.0, 0.2),
        "task.join_rate": (0.0, 0.01),
    }
    validate_config(cfg)
    env = build_env(cfg.task, cfg.observation, 1, seed=0)
    assert env.open_population and not env.asynchronous


def test_leader_lossy_dqn_is_leader_robust_dqn_with_loss_and_jitter_and_that_is_leader_ctde_dqn_at_8_rounds():
    cfg, base = compose_config(["experiment=leader_lossy_dqn"]), compose_config(["experiment=leader_robust_dqn"])
    assert _diff(base, cfg) == {"observation.message_loss": (0.0, 0.2), "observation.clock_jitter": (0, 1)}
    assert _diff(compose_config(["experiment=leader_ctde_dqn"]), base) == {"observation.rounds_per_step": (4, 8)}
    validate_config(cfg)
    env = build_env(cfg.task, cfg.observation, 1, seed=0)
    assert env.asynchronous and env.engine.channel is not None and not env.open_population
