"""Batched swarm worlds: the task interface, observation modules, the TorchRL env and the PettingZoo adapter."""

from scarlib.envs.observation import Observation
from scarlib.envs.swarm_env import SwarmEnv
from scarlib.envs.task import MOVES, Task, WorldState

__all__ = ["MOVES", "Observation", "SwarmEnv", "Task", "WorldState"]
