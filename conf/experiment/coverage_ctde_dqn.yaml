# @package _global_
# Coverage (spread around a base, stay linked to it): 50 agents, one shared DQN policy (CTDE).
defaults:
  - override /task: coverage
  - override /algorithm: dqn
  - override /mode: ctde
trainer:
  iterations: 100
