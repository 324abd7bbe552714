# DQN, double Q-learning with a hard-synced target network; one shared Q-net (ctde) or one per agent (dtde).
# `algorithm=dqn_original` restores the original ScaRLib hyper-parameters.
defaults:
  - /schema_dqn@_here_
  - _self_

lr: 1.0e-3
lr_anneal_iterations: 0     # > 0: lr falls linearly to lr_end over this many iterations
lr_end: null               # null: lr
gamma: 0.9
shaped_components: []     # reward components learned as (c(s') - c(s)) / (1 - gamma): potential-based shaping
optimizer: adam
minibatch_size: 64         # frames (each holds all N agents' transitions)
buffer_size: 20000         # frames
updates_per_iteration: 100
loss_function: smooth_l1
double_dqn: true
target_update: hard
target_update_interval: 100
eps_init: 0.9
eps_end: 0.05
eps_anneal_iterations: 40
clip_mode: value
grad_clip: 1.0
tau: 0.005                 # soft-update rate (target_update: soft)
max_updates_per_iteration: null   # a cap on optimizer steps per iteration, for quick checks
average_from_iteration: null   # from this iteration on, evaluate and export the average of the weights
dueling: false               # true: Q = V + A - mean(A) (a value and one advantage per action)
n_steps: 1                   # > 1: n-step targets (the discounted sum of n rewards, then gamma^n * max Q)
