# @package _global_
# Cohesion & collision (thesis 6.1): 50 agents, one DQN per agent, each trained on its own transitions.
defaults:
  - override /task: flocking
  - override /algorithm: dqn
  - override /mode: dtde
trainer:
  iterations: 100           # x 8 episodes of 100 steps = 800 episodes (the original trained 500)
  eval_every: 10
