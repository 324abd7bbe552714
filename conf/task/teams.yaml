# Teams: leaders elected by the S block every step (grain g), partitions by G (each device joins the team of
# its nearest leader); reward = collision - distance to the own team's leader. 9 actions (8 moves + stay).
defaults:
  - /schema_teams@_here_
  - _self_

n_agents: 50
k: 5
delta: 0.2
step_size: 0.05
spawn_half_side: 5.0
spawn_reference_n: 50
episode_length: 100
collision_floor: -10.0
grain: 2.0              # g: leaders are >= g apart (shortest-path distance), every device < g from one
structure_rounds: 2     # rounds of the structure program (S, G) per env step; its state carries over
spawn_rounds: 30        # rounds at spawn, from a fresh state
collision_weight: 1.0
leader_distance_weight: 1.0
