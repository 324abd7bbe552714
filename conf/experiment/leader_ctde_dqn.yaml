# @package _global_
# Follow the leader (thesis 6.2): 50 followers, a still leader while training (it moves in evaluation).
# The gradient toward the leader runs over symmetric 5-NN links (task=leader_linked) and the leader vector's
# length is the gradient's distance (observation=leader_distance): with the original's directed graph and
# hop-length vector the distance term is unobservable noise and clumps lose the leader (see the README).
defaults:
  - override /task: leader_linked
  - override /observation: leader_distance
  - override /algorithm: dqn
  - override /mode: ctde
trainer:
  iterations: 100
  num_envs: 8
  frames_per_batch: 800
  eval_every: 10
  eval_envs: 4
  checkpoint_every: 20
