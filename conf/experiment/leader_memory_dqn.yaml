# @package _global_
# leader_comm_dqn whose agents also keep a learned state between steps (model.memory, a learned rep): what a
# follower heard keeps travelling two hops per step, step after step (docs/learned-fields.md).
defaults:
  - leader_comm_dqn
  - _self_
model:
  memory: 16
