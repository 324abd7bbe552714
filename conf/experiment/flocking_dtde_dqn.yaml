# @package _global_
# Cohesion & collision (thesis 6.1): 50 agents, one DQN per agent, each trained on its own transitions only.
# A per-agent net sees 1/N of the swarm's experience, so the budget is scaled per agent, not per swarm: 32 parallel
# worlds give each agent 3,200 of its own transitions per iteration (the CTDE preset: 800), and an update draws 256
# of them per agent (the CTDE net: 64 frames x 50 agents); the update costs the same as CTDE's (one batched net).
defaults:
  - override /task: flocking
  - override /algorithm: dqn
  - override /mode: dtde
trainer:
  iterations: 150
  num_envs: 32
  frames_per_batch: 3200
  eval_every: 25
algorithm:
  n_steps: 3
  loss_function: l2
  minibatch_size: 256         # frames: 256 of each agent's own transitions per update
  eps_anneal_iterations: 40
  average_from_iteration: 110 # the greedy policy is the average of the last 40 iterations' weights
