defaults:
  - base_model
  - _self_

hidden: [64, 64]
activation: relu
input_size: null
