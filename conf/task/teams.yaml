# Teams: leaders elected by the S block every step (grain g), partitions by G (each device joins the team of
# its nearest leader); reward = collision - distance to the own team's leader. 9 actions (8 moves + stay).
defaults:
  - /schema_teams@_here_
  - /task_common@_here_
  - _self_

grain: 2.0              # g: leaders are >= g apart (shortest-path distance), every device < g from one
structure_rounds: 2     # rounds of the structure program (S, G) per env step; its state carries over
spawn_rounds: 30        # rounds at spawn, from a fresh state
collision_weight: 1.0
leader_distance_weight: 1.0
