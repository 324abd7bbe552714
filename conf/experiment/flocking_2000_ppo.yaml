# @package _global_
# flocking_ctde_ppo trained at 2,000 agents in one env (docs/results.md).
defaults:
  - flocking_ctde_ppo
  - _self_
task:
  n_agents: 2000
trainer:
  num_envs: 1
  frames_per_batch: 100     # one 100-step episode an iteration
  eval_every: 0
  checkpoint_every: 50
algorithm:
  minibatch_size: 4         # frames (8,000 agent samples); 25 minibatches an epoch
