# @package _global_
# leader_comm_dqn whose agents also keep a learned state between steps (model.memory, a learned rep), so what the
# leader's neighbours sense keeps travelling two hops per step, step after step; max folds relay it better than
# attention (docs/learned-fields.md).
defaults:
  - leader_comm_dqn
  - _self_
model:
  memory: 16
  aggregate: max
