# @package _global_
# Follow the leader (thesis 6.2): 50 followers, a still leader while training (it moves in evaluation).
# The gradient toward the leader runs over symmetric 5-NN links (task=leader_linked); the observation is in
# units of δ (observation=leader_crowding: neighbour vectors / δ, a crowding vector, leader vector of length
# ln(1 + g/δ)). Reward = 4 x collision + 0.1 x (-distance to the leader). Measured choices (see the README):
# - Shaping (algorithm.shaped_components): the distance term is learned as its change, (c(s') - c(s)) / (1 - γ),
#   the potential-based shaping that keeps the optimal policy. Unshaped, Q ~ -0.1 d / (1 - γ) (-10 to -60) while
#   the gap between moves is ~0.01: seeds 0/1/2 cut the distance by 59/41/61% at N=50 with 0.8-3.3% of
#   followers colliding; shaped, 65/66/66% with none colliding (the scripted follower: 60%, 68% colliding).
# - Distance weight 0.1: at 1 the distance term swamps the collision term and the swarm collides.
# - Crowding vector: with neighbour vectors / δ alone a nearly overlapping neighbour reads as a vector near zero
#   (the padding value), and followers closer than δ/2 moved at cosine ~0 to "away from it".
# - Training worlds wider than evaluation's (task=leader_linked_spread: spawn square x U[1, 2], in half the worlds
#   the leader's position x U[1, 3]), so followers as far from the leader as at N=200 meet known inputs.
# - γ 0.95 and the average of the weights from iteration 90 (algorithm.average_from_iteration): the greedy
#   policy of the online network swings from one iteration to the next late in training.
defaults:
  - override /task: leader_linked_spread
  - override /observation: leader_crowding
  - override /algorithm: dqn
  - override /mode: ctde
task:
  leader_distance_weight: 0.1
  collision_weight: 4.0
algorithm:
  gamma: 0.95
  eps_anneal_iterations: 30
  average_from_iteration: 90
  shaped_components: [distance_to_leader]
trainer:
  iterations: 120
  eval_every: 40
  checkpoint_every: 40
