# Only the leader's direct neighbours sense it: neighbour vectors / δ (2k), the vector to the leader / δ where it is
# a direct neighbour, zeros elsewhere (2), 1/0 "I see the leader" (1). No gradient: the rest must be told (model=comm).
defaults:
  - /schema_observation@_here_
  - /observation_common@_here_
  - _self_

_target_: scarlib.envs.observation.LeaderLocalObservation
name: leader_local
program: scarlib.envs.observation.scaled_neighbour_vectors_and_local_leader
rounds_per_step: 2       # the leader's flag travels through nbr: it is known from a step's second round on
requires: [leader, delta]
sensing_range: null      # world units (δ = 0.2); null: every follower linked to the leader on the task's graph
