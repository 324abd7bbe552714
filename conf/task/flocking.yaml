# Cohesion and collision (thesis 6.1, code scale): 8 moves of 0.05 per axis, delta = 0.2.
defaults:
  - /schema_flocking@_here_
  - _self_

n_agents: 50
k: 5
delta: 0.2
step_size: 0.05
spawn_half_side: 5.0
spawn_reference_n: 50
episode_length: 100
collision_floor: -10.0
cohesion_weight: 1.0
collision_weight: 1.0
