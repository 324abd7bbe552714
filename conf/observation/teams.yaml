# The k nearest neighbours' vectors (2k), the vector toward the own team's leader along a gradient restricted to
# the team (next hop, rescaled to the route's length; 2), and whether the device leads its team (1): 2k + 3.
defaults:
  - /schema_observation@_here_
  - _self_

name: teams
program: scarlib.tasks.teams.teams_observation
rounds_per_step: 2
requires: [leader, team, k_nearest]
