# DQN with the original ScaRLib hyper-parameters (SEED-NOTES): gamma 0.9, RMSprop 5e-4, batch 32, replay 10,000,
# hard target sync every 100 updates, Smooth-L1, gradient value clip 1.0, MLP 64-64. The original decayed
# epsilon exponentially per episode (0.9 * 0.9^t, floor 0.01); TorchRL's EGreedyModule decays linearly.
defaults:
  - /schema_dqn@_here_
  - _self_

lr: 5.0e-4
lr_anneal_iterations: 0
lr_end: null
gamma: 0.9
shaped_components: []     # reward components learned as (c(s') - c(s)) / (1 - gamma): potential-based shaping
optimizer: rmsprop
minibatch_size: 32
buffer_size: 10000
updates_per_iteration: 50
loss_function: smooth_l1
double_dqn: false
target_update: hard
target_update_interval: 100
eps_init: 0.9
eps_end: 0.01
eps_anneal_iterations: 50
clip_mode: value
grad_clip: 1.0
tau: 0.005                 # soft-update rate (target_update: soft)
max_updates_per_iteration: null   # a cap on optimizer steps per iteration, for quick checks
average_from_iteration: null   # from this iteration on, evaluate and export the average of the weights
dueling: false               # true: Q = V + A - mean(A) (a value and one advantage per action)
n_steps: 1                   # > 1: n-step targets (the discounted sum of n rewards, then gamma^n * max Q)
