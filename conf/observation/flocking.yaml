# The k nearest neighbours' relative positions, sorted by distance, zero-padded (2k numbers).
defaults:
  - /schema_observation@_here_
  - /observation_common@_here_
  - _self_

name: flocking
program: scarlib.envs.observation.neighbour_vectors
rounds_per_step: 1
requires: []
