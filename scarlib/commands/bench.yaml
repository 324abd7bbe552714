# scarlib-bench: a Hydra app over scarlib.commands.bench.
defaults:
  - schema_bench
  - command
  - _self_

hydra:
  job:
    name: scarlib-bench
  help:
    app_name: scarlib-bench
    header: |
      scarlib-bench [aggregate|env|train] [key=value ...]: throughput, one line per measurement.
        aggregate  gradient rounds of the field-calculus engine: device-rounds/s
        env        random-action env steps (world, neighbour search, observation program, reward): agent-steps/s
        train      end-to-end training (collect + update; no evaluation): agent-steps/s, the collect/train split,
                   the updates' matmul GFLOP/s against this machine's fp32 matmul peak (iterations >= 2)
    footer: |
      Options (schema scarlib.config.schema.BenchConfig):
        what              aggregate, env or train (also accepted as the first argument)
        task              env, train: a task config (flocking, leader, ...)
        n_agents          env, train: agents; aggregate: devices per environment
        sweep_n           env: [N,...], one line each          num_envs   environments in the batch
        steps             env steps / aggregate rounds timed   iterations train iterations (the first untimed)
        algorithm, mode   train: dqn, ppo, vdn, ...; ctde, dtde, federated
        frames_per_batch  train: env frames per iteration (null: the preset's)
        hidden            train: layer widths, e.g. [256,256]
        overrides         train: more scarlib-train overrides, quoted, e.g. ['algorithm.critic=centralized']
        json              one JSON object per line          threads    torch threads (0: one per core)
      Example: scarlib-bench train algorithm=ppo "overrides=[algorithm.epochs=45,algorithm.minibatch_size=400]" json=true
      --cfg job prints the resolved options; Hydra's own flags: --hydra-help.
