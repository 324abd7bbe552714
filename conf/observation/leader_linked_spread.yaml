# The leader observation for task=leader_linked_spread (selected by `observation: ${task}`).
defaults:
  - leader
  - _self_
