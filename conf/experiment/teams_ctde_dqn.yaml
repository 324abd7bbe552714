# @package _global_
# Teams (leaders by S, partitions by G every step): 50 agents, one shared DQN policy (CTDE).
defaults:
  - override /task: teams
  - override /algorithm: dqn
  - override /mode: ctde
task:
  leader_distance_weight: 0.1   # at 1 the distance term swamps the collision term and the scripted policy wins
  collision_weight: 2.0
trainer:
  iterations: 100
