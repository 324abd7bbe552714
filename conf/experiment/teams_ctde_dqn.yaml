# @package _global_
# Teams (leaders by S, partitions by G every step): 50 agents, one shared DQN policy (CTDE).
defaults:
  - override /task: teams
  - override /algorithm: dqn
  - override /mode: ctde
trainer:
  iterations: 100
  num_envs: 8
  frames_per_batch: 800
  eval_every: 20
  eval_envs: 4
  checkpoint_every: 20
