# Neighbour vectors + a vector toward the leader (the gradient's direction, as `leader`) whose length is the
# gradient's distance to the leader, not the next hop's length (2k + 2 numbers, zeros until a route is known).
defaults:
  - /schema_observation@_here_
  - _self_

name: leader_distance
program: scarlib.envs.observation.neighbour_vectors_and_leader_at_distance
rounds_per_step: 4
requires: [leader]
