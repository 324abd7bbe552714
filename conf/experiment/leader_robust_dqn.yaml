# @package _global_
# leader_ctde_dqn whose observation program runs 8 rounds per step instead of 4, so the gradient to the leader
# re-stabilises within a step even when messages are lost (docs/asynchrony.md).
defaults:
  - leader_ctde_dqn
  - _self_
observation:
  rounds_per_step: 8
