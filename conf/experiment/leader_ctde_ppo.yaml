# @package _global_
# Follow the leader with PPO: one shared actor (ctde), local critic (IPPO; algorithm.critic=centralized: MAPPO), on
# leader_ctde_dqn's task and observation. At entropy_coef 0.01 and lr 3e-4 the actor stayed near uniform (1.7-2.0
# of 2.2 nats after 120 iterations) and its greedy mode collided (1.7-3.2% of followers), whatever the collision weight.
defaults:
  - override /task: leader_linked_spread
  - override /observation: leader_crowding
  - override /algorithm: ppo
  - override /mode: ctde
task:
  leader_distance_weight: 0.1   # at 1 the distance term swamps the collision term
  collision_weight: 8.0
algorithm:
  gamma: 0.95
  shaped_components: [distance_to_leader]   # potential-based: the same optimal policy, no -d/(1 - γ) offset
  entropy_coef: 0.001
  lr: 1.0e-3
trainer:
  iterations: 120
  num_envs: 16
  frames_per_batch: 1600
  eval_every: 40
