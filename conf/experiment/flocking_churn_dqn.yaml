# @package _global_
# flocking_ctde_dqn trained in an open population (issue 37, docs/asynchrony.md): 20% of the swarm dies at step 50
# of every episode and dead slots come back at a small rate, so the policy sees the swarm re-forming around gaps.
defaults:
  - flocking_ctde_dqn
  - _self_
task:
  fail_at_step: 50
  fail_fraction: 0.2
  join_rate: 0.01           # per dead slot and step: about 40% of the dead are back by step 100 (1 - 0.99^50)
