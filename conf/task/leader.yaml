# Follow the leader (thesis 6.2): 9 actions, a scripted leader device, reward = collision - distance.
defaults:
  - /schema_leader@_here_
  - _self_

n_agents: 50
k: 5
delta: 0.2
step_size: 0.05
spawn_half_side: 5.0
spawn_reference_n: 50
episode_length: 100
collision_floor: -10.0
leader_moves: false   # still while training; scarlib-eval sets it true
change_every: 10      # h
collision_weight: 1.0
leader_distance_weight: 1.0
