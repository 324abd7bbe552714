# Value decomposition (VDN), ctde only. mixer: neighbourhood (the default: per agent, the VDN sum of the Q values of
# the agent and its mutual k-nearest neighbours, trained on their summed reward) or team (the textbook sum over all
# N on the team reward: on 50-agent flocking each agent's own term is 1/50 of one TD error and it does not reach
# the bar; docs/results.md). Everything else as algorithm=dqn (exploration, buffer, target updates).
defaults:
  - dqn                    # its values; then the VDN schema (a DQN schema with a mixer)
  - /schema_vdn@_here_
  - _self_

double_dqn: false          # QMixerLoss has no double-Q variant
mixer: neighbourhood       # or team: the textbook sum over all N
