# @package _global_
# leader_memory_dqn whose messages are also trained, in centralised training, to tell each agent the way to the
# leader: an auxiliary loss on predicting the task's privileged leader_direction from what it heard and kept
# (model.predict). The policy still reads only leader_local and its neighbours' messages (docs/learned-fields.md).
defaults:
  - leader_memory_dqn
  - _self_
model:
  predict: [leader_direction]
