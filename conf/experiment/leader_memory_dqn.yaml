# @package _global_
# leader_comm_dqn whose agents also keep a learned state between steps (model.memory, a learned rep), so what the
# leader's neighbours sense keeps travelling, step after step; max folds relay it better than attention, and 4
# rounds per step (the hand-written leader program's budget) better than 2 (docs/learned-fields.md).
defaults:
  - leader_comm_dqn
  - _self_
model:
  memory: 16
  aggregate: max
  rounds: 4
trainer:
  iterations: 200               # a learned relay keeps improving past the hand-written program's 120
algorithm:
  average_from_iteration: 150   # the greedy policy: the average of the last 50 iterations' weights
