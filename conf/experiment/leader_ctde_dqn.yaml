# @package _global_
# Follow the leader (thesis 6.2): 50 followers, a still leader while training (it moves in evaluation).
# The gradient toward the leader runs over symmetric 5-NN links (task=leader_linked); the observation is in
# units of δ (observation=leader_crowding: neighbour vectors / δ, a crowding vector, leader vector of length
# ln(1 + g/δ)). Reward = 2 x collision + 0.1 x (-distance to the leader): at distance weight 1 the distance term
# (~ -5 a step, Q ~ -50) swamps the collision term's action gap and the trained swarm collides (66% of followers
# closer than δ/2 at N=50); at 0.1 the collision term dominates next to a neighbour while the distance still
# steers (see the README).
# Crowding vector: with neighbour vectors / δ alone a nearly overlapping neighbour reads as a vector near zero
# (the padding value) and followers closer than δ/2 moved at cosine ~0 to "away from it" (spawn pairs stayed
# stuck, seed 2: 5% colliding at step 100); with it, 0.6-0.8. Collision weight 2 (1: 3.8% colliding, seed 2).
# Training worlds are wider than evaluation's (task=leader_linked_spread: spawn square x U[1, 2], in half the
# worlds the leader's position x U[1, 3]): trained on the plain square, followers farther than ~8 from the
# leader at N=200 (most of them) met inputs beyond training and followed the leader's direction with cosine
# 0.2-0.4 instead of ~0.7. 120 iterations: at 40 the collisions were still falling (seed 1: 14% -> 5.5%).
defaults:
  - override /task: leader_linked_spread
  - override /observation: leader_crowding
  - override /algorithm: dqn
  - override /mode: ctde
task:
  leader_distance_weight: 0.1
  collision_weight: 2.0
algorithm:
  eps_anneal_iterations: 30
trainer:
  iterations: 120
  eval_every: 40
  checkpoint_every: 40
