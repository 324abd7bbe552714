# k neighbour vectors (2k), the vector toward the own team's leader inside the team (2), leads its team (1).
defaults:
  - /schema_observation@_here_
  - /observation_common@_here_
  - _self_

name: teams
program: scarlib.tasks.teams.teams_observation
rounds_per_step: 2
requires: [leader, team, k_nearest]
