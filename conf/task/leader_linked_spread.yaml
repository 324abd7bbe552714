# leader_linked with wider training worlds: each world's spawn square scaled by a factor uniform in [1, 2], and in
# half the worlds the leader's position by one in [1, 3], so the replay holds followers as far from the leader as
# evaluation at N = 200 puts them. Evaluation spawns in the plain square (the task's evaluation_overrides).
defaults:
  - leader_linked
  - _self_

train_spawn_scale: 2.0
train_leader_scale: 3.0
