# The values of the keys every task has (scarlib.config.schema.TaskConfig), at the thesis' code scale; each task's
# YAML extends it after its own schema (`- /task_common@_here_`) and may change any of them.
n_agents: 50
k: 5                    # neighbours each agent senses
delta: 0.2              # δ: the target distance
step_size: 0.05         # a move per axis per step
spawn_half_side: 5.0    # half side of the spawn square at spawn_reference_n agents; grows with sqrt(N)
spawn_reference_n: 50
episode_length: 100
collision_floor: -10.0  # lower bound of the 2·ln(d/δ) collision term
contact_penalty: 0.0     # > 0: subtracted from the collision term while the nearest is closer than δ/2 (a collision)
# churn (open populations): n_agents is the maximum population; off by default (a closed population)
initial_alive_fraction: 1.0  # share of the agent slots alive at spawn
fail_at_step: null      # a step: fail_fraction of the alive agents die then
fail_fraction: 0.0
fail_rate: 0.0          # per alive agent and step: probability that it dies
join_rate: 0.0          # per dead slot and step: probability that it comes back, near a random alive agent
join_at_step: null      # a step: join_count dead slots come back then (scarlib-eval add_agents)
join_count: 0
