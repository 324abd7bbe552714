# Cohesion and collision (thesis 6.1): keep the k nearest neighbours at about δ; 8 moves of step_size per axis.
defaults:
  - /schema_flocking@_here_
  - /task_common@_here_
  - _self_

cohesion_weight: 1.0
collision_weight: 1.0
