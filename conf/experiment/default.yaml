# @package _global_
# The default experiment: flocking, 50 agents, one shared DQN policy (CTDE); about two minutes on 2 CPU cores.
