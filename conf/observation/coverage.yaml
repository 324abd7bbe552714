# The k nearest in-range neighbours' vectors (2k, zero-padded) and the fraction of the swarm linked to the base
# (1; counted by C each step, 0 on a device cut off from the base): 2k + 1 numbers.
defaults:
  - /schema_observation@_here_
  - _self_

name: coverage
program: scarlib.tasks.coverage.coverage_observation
rounds_per_step: 1
requires: [connected_count, swarm_size, k_nearest]
