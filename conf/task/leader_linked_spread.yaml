# leader_linked in wider training worlds, so followers meet in training the distances evaluation at N=200 has.
defaults:
  - leader_linked
  - _self_

train_spawn_scale: 2.0   # each training world's spawn square x U[1, 2]
train_leader_scale: 3.0  # in half of them the leader's position x U[1, 3]; evaluation spawns in the plain square
