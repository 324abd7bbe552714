# The original's leader observation (12 numbers), for task=leader_linked (selected by `observation: ${task}`).
defaults:
  - leader
  - _self_
