# Value decomposition (VDN): per-agent Q values summed by a VDN mixer, trained on the team reward (ctde only).
# Everything else as algorithm=dqn (exploration, buffer, target updates), whose values it takes.
defaults:
  - dqn                    # its values; then the VDN schema (a DQN schema with a mixer)
  - /schema_vdn@_here_
  - _self_

double_dqn: false          # QMixerLoss has no double-Q variant
mixer: team                # the textbook sum over all N; algorithm=vdn_local sums over each neighbourhood
