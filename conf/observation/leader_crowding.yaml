# leader_scaled plus a crowding vector (away from neighbours closer than δ) before the leader vector: 2k + 4 numbers.
defaults:
  - /schema_observation@_here_
  - /observation_common@_here_
  - _self_

name: leader_crowding
program: scarlib.envs.observation.scaled_neighbour_vectors_crowding_and_leader
rounds_per_step: 4
requires: [leader, delta]
