# The k nearest in-range neighbours' vectors (2k, zero-padded) and the fraction of the swarm linked to the base (1).
defaults:
  - /schema_observation@_here_
  - /observation_common@_here_
  - _self_

name: coverage
program: scarlib.tasks.coverage.coverage_observation
rounds_per_step: 1
requires: [connected_count, swarm_size, k_nearest]
