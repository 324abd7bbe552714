# In units of δ: neighbour vectors / δ, the leader vector ln(1 + g/δ) long (g: gradient distance): 2k + 2 numbers.
defaults:
  - /schema_observation@_here_
  - /observation_common@_here_
  - _self_

name: leader_scaled
program: scarlib.envs.observation.scaled_neighbour_vectors_and_leader
rounds_per_step: 4
requires: [leader, delta]
