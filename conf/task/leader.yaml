# Follow the leader (thesis 6.2): 9 actions, a scripted leader device, reward = collision - distance.
defaults:
  - /schema_leader@_here_
  - /task_common@_here_
  - _self_

leader_moves: false   # still while training; scarlib-eval sets it true
change_every: 10      # h
train_spawn_scale: 1.0   # training worlds' spawn square x U[1, s] (evaluation: 1)
train_leader_scale: 1.0  # in half the training worlds the leader's position x U[1, s] (evaluation: 1)
leader_step_size: null   # the moving leader's step (null: the followers' step_size)
collision_weight: 1.0
leader_distance_weight: 1.0
