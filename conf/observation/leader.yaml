# Neighbour vectors + the direction toward the leader along the aggregate gradient (2k + 2 numbers).
defaults:
  - /schema_observation@_here_
  - /observation_common@_here_
  - _self_

name: leader
program: scarlib.envs.observation.neighbour_vectors_and_leader
rounds_per_step: 4     # the gradient keeps up with a moving leader
requires: [leader]
