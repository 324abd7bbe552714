# @package _global_
# leader_robust_dqn trained over an imperfect channel (docs/asynchrony.md): each link's message of a round is lost
# with probability 0.2, and the devices' firing intervals jitter by a round, so the gradient to the leader the
# agents observe is stale and noisy.
defaults:
  - leader_robust_dqn
  - _self_
observation:
  message_loss: 0.2
  clock_jitter: 1
