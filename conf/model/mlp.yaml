defaults:
  - /schema_model@_here_
  - _self_

hidden: [64, 64]
activation: relu
input_size: null
