# @package _global_
# leader_memory_dqn whose agents also keep 4 learned gradients (model.gradients: distance_to with a learned source
# and link metric, softmin folds, 16 per step), trained 120 iterations; under DQN they do not learn the way to the
# leader (scripts/gradient_probe.py), so it trails leader_memory_dqn (docs/learned-fields.md).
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
