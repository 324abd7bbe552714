# Value decomposition (VDN): per-agent Q values summed by a VDN mixer, trained on the team reward (ctde only).
# Exploration, buffer and target updates as DQN. QMixerLoss has no double-Q variant.
defaults:
  - /schema_vdn@_here_
  - _self_

lr: 1.0e-3
gamma: 0.9
optimizer: adam
batch_size: 64
buffer_size: 20000
updates_per_iteration: 100
loss_function: smooth_l1
double_dqn: false
target_update: hard
target_update_interval: 100
eps_init: 0.9
eps_end: 0.05
eps_anneal_iterations: 40
clip_mode: value
grad_clip: 1.0
