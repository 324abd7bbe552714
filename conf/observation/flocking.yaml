# The k nearest neighbours' relative positions, sorted by distance, zero-padded (2k numbers).
defaults:
  - base_observation
  - _self_

name: flocking
program: scarlib.envs.observation.neighbour_vectors
rounds_per_step: 1
requires: []
