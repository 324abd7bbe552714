# Follow the leader (thesis 6.2): 9 actions, a scripted leader device, reward = collision - distance.
defaults:
  - /schema_leader@_here_
  - /task_common@_here_
  - _self_

leader_moves: false   # still while training; scarlib-eval sets it true
change_every: 10      # h
leader_step_size: null   # the moving leader's step (null: the followers' step_size)
collision_weight: 1.0
leader_distance_weight: 1.0
