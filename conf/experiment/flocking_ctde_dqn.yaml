# @package _global_
# Cohesion & collision (thesis 6.1): 50 agents, one shared DQN policy trained on all agents' transitions.
defaults:
  - override /task: flocking
  - override /algorithm: dqn
  - override /mode: ctde
trainer:
  iterations: 100           # x 8 episodes of 100 steps = 800 episodes (the original trained 500)
  eval_every: 10
algorithm:
  n_steps: 3                # with one-step Huber targets the swarm contracted slower the larger it was
  loss_function: l2
