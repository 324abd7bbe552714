# @package _global_
# leader_ctde_dqn's hand-written gradient to the leader with learned messages beside it (model=comm): hand-written
# and learned fields in one program; the same network without the exchange is leader_ctde_dqn (docs/learned-fields.md).
defaults:
  - leader_ctde_dqn
  - override /model: comm
  - _self_
model:
  aggregate: max
  rounds: 2
