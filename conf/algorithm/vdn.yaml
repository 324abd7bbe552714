# Value decomposition: per-agent Q values summed by a VDN mixer, trained on the team reward (ctde only).
# Exploration, buffer and target updates as DQN (the original's hyper-parameters).
defaults:
  - base_vdn
  - _self_

lr: 5.0e-4
gamma: 0.9
optimizer: rmsprop
batch_size: 32
buffer_size: 10000
updates_per_iteration: 50
loss_function: smooth_l1
target_update: hard
target_update_interval: 100
eps_init: 0.9
eps_end: 0.01
eps_anneal_iterations: 50
clip_mode: value
max_grad_norm: 1.0
