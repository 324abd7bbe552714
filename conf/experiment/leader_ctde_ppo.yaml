# @package _global_
# Follow the leader with PPO: one shared actor (ctde), local critic (IPPO; algorithm.critic=centralized: MAPPO).
defaults:
  - override /task: leader_linked
  - override /observation: leader_scaled
  - override /algorithm: ppo
  - override /mode: ctde
task:
  leader_distance_weight: 0.1   # at 1 the distance term swamps the collision term
trainer:
  iterations: 40
  eval_every: 10
