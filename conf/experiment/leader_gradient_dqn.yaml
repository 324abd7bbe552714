# @package _global_
# leader_memory_dqn whose agents also keep 2 learned gradients (model.gradients: distance_to with a learned source
# and link metric, softmin folds, 4 relaxations per step), and whose centralised training tells them the way to the
# leader (model.predict: the prediction head reads the gradients' heading), so the loss reaches their sources
# directly; 200 iterations, as leader_memory_dqn (docs/learned-fields.md).
defaults:
  - leader_memory_dqn
  - _self_
model:
  gradients: 2
  gradient_rounds: 4
  predict: [leader_direction]
