# @package _global_
# Flocking to the bar in under a minute of training on 2 cores: VDN over each agent's aggregate neighbourhood
# (algorithm=vdn_local), the cohesion term learned through potential-based shaping (its change,
# (c(s') - c(s)) / (1 - γ), in place of c(s'): the same optimal policy without the -d/(1 - γ) offset in every
# Q-value), 45 iterations with ε annealed over 15 and the greedy policy averaged from iteration 32.
# Measured (README, "Time to quality"): at 40 iterations two seeds of three reached 2.0-2.1δ; 16 envs of 50 steps
# an iteration (faster collection) or 80 updates an iteration (faster training) missed the bar on seed 0.
defaults:
  - override /task: flocking
  - override /algorithm: vdn_local
  - override /mode: ctde
algorithm:
  eps_anneal_iterations: 15
  average_from_iteration: 32
  shaped_components: [cohesion]
trainer:
  iterations: 45
  eval_every: 9
  checkpoint_every: 0
