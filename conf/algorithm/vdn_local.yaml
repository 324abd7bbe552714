# VDN over each agent's aggregate neighbourhood (not the textbook method: that is `algorithm=vdn`): per agent,
# the VDN sum of the Q values of the agent and its mutual k-nearest neighbours, trained on their summed reward
# (scarlib/algorithms/vdn.py). Same per-agent net, exploration, buffer and target updates as `algorithm=vdn`.
defaults:
  - vdn
  - _self_

mixer: neighbourhood
