# @package _global_
# Teams (leaders by S, partitions by G every step): 50 agents, one shared DQN policy (CTDE).
# Reward = 2 x collision + 0.1 x (-distance to the own leader), as the leader preset weighs it: at weights 1/1 the
# distance term swamps the collision term's action gap and the learned policy trailed the scripted one (episode
# reward per step -0.413 against -0.313 at N=50); with these weights it beats it (see the README).
defaults:
  - override /task: teams
  - override /algorithm: dqn
  - override /mode: ctde
task:
  leader_distance_weight: 0.1
  collision_weight: 2.0
trainer:
  iterations: 100
