# @package _global_
# Flocking to the bar in under a minute of training on 2 cores (docs/results.md).
defaults:
  - override /task: flocking
  - override /algorithm: vdn
  - override /mode: ctde
algorithm:
  eps_anneal_iterations: 15
  average_from_iteration: 32
  shaped_components: [cohesion]   # potential-based: the same optimal policy without the -d/(1 - γ) Q offset
trainer:
  iterations: 45
  eval_every: 9
  checkpoint_every: 0
