# MAPPO as BenchMARL 1.5 runs it by default (its mappo.yaml and base_experiment.yaml), so that
# scripts/versus_benchmarl.py times the same loss on both sides.
defaults:
  - ppo
  - _self_

critic: centralized
normalize_advantage: false
loss_critic_type: l2
entropy_coef: 0.0
lmbda: 0.9
lr: 5.0e-5
grad_clip: 5.0
