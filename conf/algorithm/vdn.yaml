# Value decomposition: per-agent Q values summed by a VDN mixer, trained on the team reward (ctde only).
defaults:
  - base_vdn
  - _self_
