# @package _global_
# flocking_ctde_dqn trained at 2,000 agents in one env (docs/results.md).
# Why: small minibatches from a short replay, the cohesion term shaped and the weights averaged keep it to minutes.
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
  minibatch_size: 2         # frames: 4,000 transitions
  buffer_size: 2000         # the last 20 episodes
  shaped_components: [cohesion]
  average_from_iteration: 70
