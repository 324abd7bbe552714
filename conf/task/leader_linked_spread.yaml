# leader_linked with wider training worlds: each world's spawn square scaled by U[1, 2], and in half the worlds the
# leader's position by U[1, 3] (class defaults train_spawn_scale=2, train_leader_scale=3; they are constructor
# arguments, not schema keys: `+task.train_spawn_scale=...` overrides them). Evaluation spawns as leader_linked.
defaults:
  - leader_linked
  - _self_

_target_: scarlib.tasks.leader.SpreadLinkedFollowTheLeader
