# The leader observation under task=leader_linked_spread's name (the default observation is the task's name).
defaults:
  - leader
  - _self_
