# @package _global_
# Follow the leader (thesis 6.2): 50 followers, one shared DQN policy; figures: docs/results.md.
defaults:
  - override /task: leader_linked_spread
  - override /observation: leader_crowding
  - override /algorithm: dqn
  - override /mode: ctde
task:
  leader_distance_weight: 0.1   # at 1 the distance term swamps the collision term and the swarm collides
  collision_weight: 4.0
algorithm:
  gamma: 0.95
  eps_anneal_iterations: 30
  average_from_iteration: 90    # the online network's greedy policy swings between iterations late in training
  shaped_components: [distance_to_leader]   # potential-based: the same optimal policy, no -d/(1 - γ) Q offset
trainer:
  iterations: 120
  eval_every: 40
  checkpoint_every: 40
