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
      scarlib-bench [aggregate|env|train|model] [key=value ...]: throughput and memory, one line per measurement.
        aggregate  gradient rounds of the field-calculus engine: device-rounds/s
        env        random-action env steps (world, neighbour search, observation program, reward): agent-steps/s
        train      end-to-end training (collect + update; no evaluation): agent-steps/s, the collect/train split,
                   then the trained greedy policy's evaluation agent-steps/s (one episode, num_envs envs);
                   model: the network it really built (overrides=[model=comm]: learned messages)
        model      one forward/backward of the policy network (model=comm unless overrides name another) on
                   num_envs swarms of N: ms, MiB autograd saves for the backward, resident-memory growth
    footer: |
      Options (schema scarlib.config.schema.BenchConfig):
        what              aggregate, env, train or model (also accepted as the first argument)
        task              env, train, model: a task config (flocking, leader, ...)
        n_agents          env, train, model: agents; aggregate: devices per environment
        sweep_n           env, model: [N,...], one line each   num_envs   environments in the batch
        steps             env steps / aggregate rounds timed   iterations train iterations / model passes
                                                               (the first untimed)
        algorithm, mode   train: dqn, ppo, vdn, ...; train, model: ctde, dtde, federated
        frames_per_batch  train: env frames per iteration (null: the preset's)
        hidden            train, model: layer widths, e.g. [256,256]
        overrides         train, model: more scarlib-train overrides, quoted, e.g. ['algorithm.critic=centralized']
        json              one JSON object per line          threads    torch threads (0: one per core)
      Example: scarlib-bench train algorithm=ppo "overrides=[algorithm.epochs=45,algorithm.minibatch_size=400]" json=true
               scarlib-bench model sweep_n=[1000,10000] num_envs=1 "overrides=[model.rounds=2,model.aggregate=attention]"
      --cfg job prints the resolved options; Hydra's own flags: --hydra-help.
