"""Environments the runtime trains and evaluates on; importing this registers their gymnasium ids."""

import gymnasium

from runtime.envs.goalgrid import MAIN_REWARD, GoalGridBatch, GoalGridEnv

if "kpr/GoalGrid-v0" not in gymnasium.registry:
    gymnasium.register(id="kpr/GoalGrid-v0", entry_point="runtime.envs.goalgrid:GoalGridEnv")

__all__ = ["MAIN_REWARD", "GoalGridBatch", "GoalGridEnv"]
