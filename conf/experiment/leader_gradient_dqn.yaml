# @package _global_
# leader_memory_dqn whose agents also keep 2 learned gradients (model.gradients: distance_to with a learned source
# and link metric, softmin folds, 4 relaxations per step), and whose centralised training tells them the way to the
# leader (model.predict: the gradients' heading is read by the prediction head), so their sources learn to be the
# followers that see the leader (docs/learned-fields.md).
defaults:
  - leader_memory_dqn
  - _self_
model:
  gradients: 2
  gradient_rounds: 4
  predict: [leader_direction]
trainer:
  iterations: 120               # the hand-written program's training length (leader_memory_dqn's is 200)
algorithm:
  average_from_iteration: 90
