# Cohesion and collision (thesis 6.1, code scale): 8 moves of 0.05 per axis, delta = 0.2.
defaults:
  - /schema_flocking@_here_
  - /task_common@_here_
  - _self_

cohesion_weight: 1.0
collision_weight: 1.0
