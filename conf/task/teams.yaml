# Teams: leaders elected by S every step (grain g), each device in its nearest leader's team by G; 9 actions.
defaults:
  - /schema_teams@_here_
  - /task_common@_here_
  - _self_

grain: 2.0              # g: leaders are >= g apart (shortest-path distance), every device < g from one
structure_rounds: 2     # rounds of the structure program (S, G) per env step; its state carries over
spawn_rounds: 30        # rounds at spawn, from a fresh state
collision_weight: 1.0
leader_distance_weight: 1.0
