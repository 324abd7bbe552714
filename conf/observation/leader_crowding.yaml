# `leader_scaled` plus a crowding vector before the leader vector: the sum over the 5 nearest of the unit vector
# away from each neighbour times clamp(ln(δ/d), 0, 5), the direction in which the collision term rises.
# 2k + 4 numbers; the leader vector stays last.
defaults:
  - /schema_observation@_here_
  - _self_

name: leader_crowding
program: scarlib.envs.observation.scaled_neighbour_vectors_crowding_and_leader
rounds_per_step: 4
requires: [leader, delta]
