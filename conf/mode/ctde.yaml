# Centralised training, decentralised execution: one shared policy trained on all agents' experience.
defaults:
  - base_mode
  - _self_

name: ctde
share_params: true
