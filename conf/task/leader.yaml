# Follow the leader (thesis 6.2): followers approach a scripted leader they know only by a gradient; 9 actions.
defaults:
  - /schema_leader@_here_
  - /task_common@_here_
  - _self_

leader_moves: false      # still while training; scarlib-eval sets it true
change_every: 10         # h: steps between the moving leader's direction changes
train_spawn_scale: 1.0   # training worlds' spawn square x U[1, s] (evaluation: 1)
train_leader_scale: 1.0  # in half the training worlds the leader's position x U[1, s] (evaluation: 1)
leader_step_size: null   # the moving leader's step (null: the followers' step_size)
collision_weight: 1.0
leader_distance_weight: 1.0
