# Learned communication: each agent encodes its observation, then for `rounds` rounds per env step sends a learned
# message to its k nearest neighbours (the task's topology) and folds the ones it receives (docs/learned-fields.md).
# Trained end to end with the policy (DQN, VDN, PPO); ctde shares one network, dtde/federated have one per agent.
defaults:
  - /schema_comm@_here_
  - _self_

name: comm
hidden: [64, 64]          # the encoder's layers; the last width is the hidden state exchanged rounds update
activation: relu
input_size: null
message_dim: 16           # floats per message: each agent sends rounds x message_dim x 4 bytes per env step
rounds: 1
aggregate: mean           # mean | max | attention (softmax of learned scores over the neighbourhood)
relative: true            # each received message is combined with the vector to its sender
memory: 0                 # floats of learned state each agent carries to its next step (a learned rep); 0: none
gradients: 0              # learned gradients: distance_to with a learned source and link metric, softmin folds
gradient_rounds: null     # their relaxations per env step (null: rounds); each sends gradients floats
gradient_temperature: 1.0 # their softmin's temperature, in the learned link lengths' units; null: the exact min
predict: []               # privileged fields of the task (leader: [leader_direction]) an auxiliary loss trains the
                          # agents to predict from what they heard (centralised training; no policy reads them)
predict_weight: 1.0       # that loss's weight beside the algorithm's own
