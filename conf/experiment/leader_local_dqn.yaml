# @package _global_
# leader_ctde_dqn where only the leader's direct neighbours sense it (observation=leader_local) and nobody talks:
# the no-exchange row beside leader_comm_dqn (learned messages) and leader_ctde_dqn (a hand-written gradient).
defaults:
  - leader_ctde_dqn
  - override /observation: leader_local
  - _self_
