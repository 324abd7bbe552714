# @package _global_
# Cohesion & collision (thesis 6.1): 50 agents, VDN over each agent's neighbourhood (`algorithm=vdn_local`): per
# agent, the sum of the Q values of the agent and its mutual 5-nearest neighbours, trained on their summed reward.
# The textbook team sum over all 50 agents (`experiment=flocking_ctde_vdn algorithm=vdn`) hands every agent the same
# TD error of 50 summed agents (its own error: 1.3-1.4% of that error's variance, measured) and ends at 2.2-2.8δ.
# 100 iterations x 8 episodes of 100 steps = 800 episodes (the original trained 500); <= 10 min on 2 cores.
defaults:
  - override /task: flocking
  - override /algorithm: vdn_local
  - override /mode: ctde
trainer:
  iterations: 100
  eval_every: 10
