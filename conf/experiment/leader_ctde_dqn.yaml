# @package _global_
# Follow the leader (thesis 6.2): 50 followers, a still leader while training (it moves in evaluation).
defaults:
  - override /task: leader
  - override /algorithm: dqn
  - override /mode: ctde
trainer:
  iterations: 100
  num_envs: 8
  frames_per_batch: 800
  eval_every: 10
  eval_envs: 4
  checkpoint_every: 20
