# Decentralised training and execution: one parameter set per agent, each trained on its own experience.
defaults:
  - base_mode
  - _self_

name: dtde
share_params: false
