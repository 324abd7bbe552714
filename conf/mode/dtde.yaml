# Decentralised training and execution: one parameter set per agent, each trained on its own experience.
defaults:
  - /schema_mode@_here_
  - _self_

name: dtde
share_params: false
