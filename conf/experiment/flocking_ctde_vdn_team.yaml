# @package _global_
# Textbook VDN on flocking: one team value Σ_i Q_i over all 50 agents, trained on the team reward. It does not reach
# the bar (docs/results.md): each agent's own Q is 1/50 of the one TD error every agent shares. The VDN that learns
# is the default mixer (experiment=flocking_ctde_vdn: over each agent's mutual k-NN neighbourhood).
defaults:
  - flocking_ctde_vdn
  - _self_
algorithm:
  mixer: team
