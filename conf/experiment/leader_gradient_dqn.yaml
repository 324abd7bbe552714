# @package _global_
# leader_memory_dqn whose agents also keep 4 learned gradients (model.gradients): distance_to with a learned source
# and a learned link metric, relaxed by min-plus folds every round, so the relay does not blur with the hop count.
defaults:
  - leader_memory_dqn
  - _self_
model:
  gradients: 4
