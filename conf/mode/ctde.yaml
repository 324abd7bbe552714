# Centralised training, decentralised execution: one shared policy trained on all agents' experience.
defaults:
  - /schema_mode@_here_
  - _self_

name: ctde
share_params: true
