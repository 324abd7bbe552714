# Federated (decentralised) training: one parameter set per agent trained on its own experience, as dtde, and
# every `gossip.every` iterations each agent averages its parameters with its neighbours' (Metropolis weights,
# symmetrised k-NN graph of environment 0) through an aggregate program; no central learner.
defaults:
  - /schema_federated@_here_
  - _self_

name: federated
share_params: false
gossip:
  every: 1
  mixing: 0.5
  k: null
  common_init: true   # every agent starts from one model (agent 0's), as FedAvg
