# @package _global_
# The default experiment: flocking, 50 agents, one shared DQN policy (CTDE); about two minutes on 2 CPU cores.
trainer:
  iterations: 60
  num_envs: 8
  frames_per_batch: 800     # one 100-step episode per env per iteration
  eval_every: 20
  eval_envs: 4
  checkpoint_every: 20
