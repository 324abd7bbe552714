# MAPPO as BenchMARL 1.5 runs it by default (its mappo.yaml and base_experiment.yaml; its Mappo builds ClipPPOLoss
# with normalize_advantage=False): PPO with a centralized critic, no advantage normalization, an L2 critic loss,
# a zero entropy weight (the entropy is still computed), GAE lambda 0.9, lr 5e-5, gradient norms clipped at 5.
# scripts/versus_benchmarl.py times scarlib against BenchMARL's MAPPO with it: the same loss on both sides.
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
