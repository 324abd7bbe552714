# PPO with GAE; critic: local (IPPO) or centralized (MAPPO).
defaults:
  - base_ppo
  - _self_
