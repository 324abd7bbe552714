# @package _global_
# Teams (leaders by S, partitions by G every step): 50 agents, one shared DQN policy (CTDE).
defaults:
  - override /task: teams
  - override /algorithm: dqn
  - override /mode: ctde
trainer:
  iterations: 100
