# PPO with GAE; critic: local (IPPO, each agent's value from its own observation) or centralized (MAPPO).
# minibatch_size is in frames (one env step, all agents), clamped to the collected batch.
defaults:
  - /schema_ppo@_here_
  - _self_

lr: 3.0e-4
lr_anneal_iterations: 0     # > 0: lr falls linearly to lr_end over this many iterations
lr_end: null               # null: lr
gamma: 0.99
shaped_components: []     # reward components learned as (c(s') - c(s)) / (1 - gamma): potential-based shaping
optimizer: adam
lmbda: 0.95
clip_epsilon: 0.2
entropy_coef: 0.01
critic_coef: 1.0
epochs: 4
minibatch_size: 100
critic: local
normalize_advantage: true
grad_clip: 1.0
loss_critic_type: smooth_l1
max_updates_per_iteration: null
