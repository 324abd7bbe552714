# The leader observation under task=leader_linked's name (the default observation is the one named as the task).
defaults:
  - leader
  - _self_
