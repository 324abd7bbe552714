# Follow the leader over symmetric 5-NN links (i and j linked when either is among the other's 5 nearest), so
# the gradient toward the leader keeps a route through clumps; observation, reward and metrics use the 5 nearest.
defaults:
  - leader
  - _self_

_target_: scarlib.tasks.leader.LinkedFollowTheLeader
