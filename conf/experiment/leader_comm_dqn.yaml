# @package _global_
# leader_local_dqn with learned messages: the followers that see the leader must tell the others
# (model=comm, attention over the neighbours' messages, 2 rounds per step); docs/learned-fields.md.
defaults:
  - leader_local_dqn
  - override /model: comm
  - _self_
model:
  aggregate: attention
  rounds: 2
