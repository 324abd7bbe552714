# @package _global_
# Cohesion & collision with PPO: one shared actor (ctde), local critic (IPPO); algorithm.critic=centralized: MAPPO.
# At entropy_coef 0.01 and lr 3e-4 the actor stayed near uniform (entropy 1.4 of 2.08 nats after 100 iterations) and
# its greedy mode missed 1.8δ with 1.25% collisions; a fixed price on each collision keeps them under 1%. At 150
# iterations one seed in three stayed at 1.84δ.
defaults:
  - override /task: flocking
  - override /algorithm: ppo
  - override /mode: ctde
task:
  contact_penalty: 5.0
trainer:
  iterations: 200
  num_envs: 16
  frames_per_batch: 1600
  eval_every: 10
algorithm:
  minibatch_size: 100
  epochs: 4
  entropy_coef: 0.001
  lr: 1.0e-3
