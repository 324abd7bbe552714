# @package _global_
# The default experiment: flocking, CTDE, DQN, budgeted to a few minutes on 2 CPU cores.
trainer:
  iterations: 60
  num_envs: 8
  frames_per_batch: 800
  eval_every: 20
  eval_envs: 4
  checkpoint_every: 20
