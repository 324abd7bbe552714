# @package _global_
# Cohesion & collision with PPO: one shared actor (ctde), local critic (IPPO); algorithm.critic=centralized: MAPPO.
defaults:
  - override /task: flocking
  - override /algorithm: ppo
  - override /mode: ctde
trainer:
  iterations: 100
  num_envs: 16
  frames_per_batch: 1600
  eval_every: 10
algorithm:
  minibatch_size: 100
  epochs: 4
