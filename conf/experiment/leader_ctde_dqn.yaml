# @package _global_
# Follow the leader (thesis 6.2): 50 followers, a still leader while training (it moves in evaluation).
# The gradient toward the leader runs over symmetric 5-NN links (task=leader_linked); the observation is in
# units of δ (observation=leader_scaled: neighbour vectors / δ, leader vector of length ln(1 + g/δ)).
# Reward = collision + 0.1 x (-distance to the leader): at weight 1 the distance term (~ -5 a step, Q ~ -50)
# swamps the collision term's action gap and the trained swarm collides (66% of followers closer than δ/2 at
# N=50); at 0.1 the collision term dominates next to a neighbour while the distance still steers (see the README).
defaults:
  - override /task: leader_linked
  - override /observation: leader_scaled
  - override /algorithm: dqn
  - override /mode: ctde
task:
  leader_distance_weight: 0.1
algorithm:
  eps_anneal_iterations: 10
trainer:
  iterations: 40
  eval_every: 10
