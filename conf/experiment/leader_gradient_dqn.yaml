# @package _global_
# leader_memory_dqn whose agents also keep 4 learned gradients (model.gradients): distance_to with a learned source
# and a learned link metric, relaxed by softmin folds 16 times per step, so that a follower's loss reaches the
# sources and links of its whole route at N = 50 and the relay does not blur with the hop count (docs/learned-fields.md).
defaults:
  - leader_memory_dqn
  - _self_
model:
  gradients: 4
  gradient_rounds: 16
trainer:
  iterations: 120               # the hand-written program's training length (leader_memory_dqn's is 200)
algorithm:
  average_from_iteration: 90
