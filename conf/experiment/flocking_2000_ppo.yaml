# @package _global_
# Cohesion & collision trained at 2,000 agents in one env: flocking_ctde_ppo's shared actor and local critic on
# one 100-step episode an iteration, 4 epochs of 25 minibatches of 4 frames (8,000 agent samples).
# Measured (README, "Large swarms in training"): mean d_i 1.77-1.81δ at N = 2,000 and 10,000.
defaults:
  - flocking_ctde_ppo
  - _self_
task:
  n_agents: 2000
trainer:
  num_envs: 1
  frames_per_batch: 100
  eval_every: 0
  checkpoint_every: 50
algorithm:
  minibatch_size: 4
