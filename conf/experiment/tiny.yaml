# @package _global_
# Seconds long, for tests and checks: still evaluates once and checkpoints.
task:
  n_agents: 8
  episode_length: 10
trainer:
  iterations: 3
  num_envs: 2
  frames_per_batch: 20
  eval_every: 3
  eval_envs: 2
  checkpoint_every: 3
algorithm:
  max_updates_per_iteration: 4
