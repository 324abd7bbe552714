# @package _global_
# Cohesion & collision trained at 2,000 agents in one env: flocking_ctde_dqn's shared DQN policy with 2-frame
# (4,000-transition) minibatches from the last 20 episodes, the cohesion term learned through potential-based
# shaping, and the greedy policy averaged from iteration 70.
# Measured (README, "Large swarms in training"): mean d_i 1.64-1.68δ at N = 2,000 and 10,000 on three training
# seeds, in ~4.5 min of training on one core; with one-step Huber targets the same run stayed at 2.22δ.
defaults:
  - flocking_ctde_dqn
  - _self_
task:
  n_agents: 2000
trainer:
  num_envs: 1
  frames_per_batch: 100     # one 100-step episode of 2,000 agents an iteration
  eval_every: 0
  checkpoint_every: 50
algorithm:
  minibatch_size: 2
  buffer_size: 2000
  shaped_components: [cohesion]
  average_from_iteration: 70
