# Follow the leader over symmetric k-NN links, so a clump of more than k followers keeps a route to the leader.
defaults:
  - leader
  - _self_

_target_: scarlib.tasks.leader.LinkedFollowTheLeader
