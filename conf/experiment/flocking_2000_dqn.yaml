# @package _global_
# Cohesion & collision trained at 2,000 agents in one env: the shared DQN policy of flocking_ctde_dqn, with
# 2-frame (4,000-transition) minibatches from the last 20 episodes, the cohesion term learned through
# potential-based shaping, 3-step targets with a squared loss, and the greedy policy averaged from iteration 70.
# Measured (README, "Large swarms in training"): mean d_i 1.64-1.68δ at N = 2,000 on three training seeds, in
# ~5 min of training on one core; with one-step Huber targets the same run stayed at 2.22δ.
defaults:
  - override /task: flocking
  - override /algorithm: dqn
  - override /mode: ctde
task:
  n_agents: 2000
trainer:
  iterations: 100
  num_envs: 1
  frames_per_batch: 100     # one 100-step episode of 2,000 agents an iteration
  eval_every: 0
  checkpoint_every: 50
algorithm:
  minibatch_size: 2
  buffer_size: 2000
  shaped_components: [cohesion]
  average_from_iteration: 70
  n_steps: 3
  loss_function: l2
