# @package _global_
# Follow the leader with PPO: one shared actor (ctde), local critic (IPPO; algorithm.critic=centralized: MAPPO);
# same task, observation and reward as leader_ctde_dqn (collision + 0.1 x (-distance to the leader)).
defaults:
  - override /task: leader_linked
  - override /observation: leader_scaled
  - override /algorithm: ppo
  - override /mode: ctde
task:
  leader_distance_weight: 0.1
trainer:
  iterations: 40
  eval_every: 10
