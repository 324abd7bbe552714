# Coverage: spread out to the communication range r around a static base while staying linked to it; 9 actions.
defaults:
  - /schema_coverage@_here_
  - /task_common@_here_
  - _self_

spawn_half_side: 1.0    # compact spawn (grows with sqrt(N)), so the swarm starts as one network
comm_range: 0.6         # r: devices within r are linked
max_hops: 64            # a route to the base longer than this counts as cut off
structure_rounds: 4     # rounds of the structure program (G, C, G) per env step; its state carries over
spawn_rounds: 60        # rounds at spawn from a fresh state, about 4 x the hop depth
spread_weight: 1.0
connectivity_weight: 1.0
