# @package _global_
# Cohesion & collision, federated: one DQN per agent trained on its own transitions (the flocking_dtde_dqn budget),
# all starting from one common model, and after every iteration each agent replaces its parameters by the
# Metropolis-weighted average of its own and its k-NN neighbours' (mixing 1): no central learner.
defaults:
  - flocking_dtde_dqn
  - override /mode: federated
  - _self_
mode:
  gossip:
    every: 1
    mixing: 1.0
trainer:
  iterations: 200             # at 150 one seed of three stayed at 1.83δ
algorithm:
  average_from_iteration: 150
