# @package _global_
# Cohesion & collision (thesis 6.1): 50 agents, one shared DQN policy trained on all agents' transitions.
# 100 iterations x 8 episodes of 100 steps = 800 episodes (the original trained 500); <= 10 min on 2 cores.
# 3-step targets with a squared loss: with one-step Huber targets the agents chased their 5th neighbour and the
# swarm contracted slower the larger it was (README, "Results").
defaults:
  - override /task: flocking
  - override /algorithm: dqn
  - override /mode: ctde
trainer:
  iterations: 100
  eval_every: 10
algorithm:
  n_steps: 3
  loss_function: l2
