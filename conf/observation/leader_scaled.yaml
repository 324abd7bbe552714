# `leader_distance` in units of δ: neighbour vectors / δ, the leader vector of length ln(1 + g/δ) along the
# gradient's direction (g: the gradient's distance to the leader). 2k + 2 numbers.
defaults:
  - /schema_observation@_here_
  - _self_

name: leader_scaled
program: scarlib.envs.observation.scaled_neighbour_vectors_and_leader
rounds_per_step: 4
requires: [leader, delta]
