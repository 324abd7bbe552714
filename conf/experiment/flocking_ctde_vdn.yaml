# @package _global_
# Cohesion & collision: 50 agents, VDN over each agent's neighbourhood (its and its mutual 5-NN's Q values summed).
# Why not the team sum over all 50 (algorithm=vdn): every agent gets one TD error of 50 agents, its own drowned.
defaults:
  - override /task: flocking
  - override /algorithm: vdn
  - override /mode: ctde
trainer:
  iterations: 100           # x 8 episodes of 100 steps = 800 episodes (the original trained 500)
  eval_every: 10
